"""One import direction: the library floor of ``pse_jax`` (what ``envs/`` and ``train/`` import)
< ``envs`` < ``train`` < the rest of ``pse_jax`` (CLIs, run folders, statistics). Read from the
source, module-level and function-local imports alike (docs/design.md §10)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pse_jax", "envs", "train")
# what envs/ and train/ build on; a module added here by a new import from envs/ or train/ must
# import neither of them
FLOOR_INCLUDES = {
    "pse_jax.symmetry",
    "pse_jax.pse",
    "pse_jax.nets",
    "pse_jax.mpn",
    "pse_jax.equivariant",
    "pse_jax.breaking",
    "pse_jax.errors",
}
ABOVE = {
    "pse_jax.train",
    "pse_jax.fit",
    "pse_jax.chunks",
    "pse_jax.memory",
    "pse_jax.metrics_log",
    "pse_jax.run_summary",
    "pse_jax.sweep",
    "pse_jax.experiment",
    "pse_jax.quantify",
    "pse_jax.tabular",
    "pse_jax.stats",
    "pse_jax.runs",
    "pse_jax.evaluate",
    "pse_jax.render",
    "pse_jax.export",
}


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """``{module: modules of the three packages it imports}``, every import statement counted
    (also those inside functions) and ``importlib.import_module("...")`` with a literal name. The
    registries of envs and algorithms name their modules as data (``envs.core._REGISTRY``,
    ``train.ALGORITHMS``) and load them on demand within their own package: not counted."""
    files = {_module(f): f for pkg in PACKAGES for f in sorted((ROOT / pkg).rglob("*.py"))}
    graph = {}
    for name, path in files.items():
        named = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                named.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                named.add(node.module)
                named.update(f"{node.module}.{a.name}" for a in node.names)
            elif (
                isinstance(node, ast.Call)
                and getattr(node.func, "attr", None) == "import_module"
                and node.args
                and isinstance(node.args[0], ast.Constant)
            ):
                named.add(node.args[0].value)
        deps = set()
        for n in named:
            parts = n.split(".")
            if parts[0] not in PACKAGES:
                continue
            # the longest prefix that is a module (``from pse_jax.pse import X`` -> pse_jax.pse)
            deps.add(
                next(
                    ".".join(parts[:k])
                    for k in range(len(parts), 0, -1)
                    if ".".join(parts[:k]) in files
                )
            )
        graph[name] = deps - {name}
    return graph


def floor(graph) -> set[str]:
    """Every ``pse_jax`` module that ``envs`` or ``train`` import, and what those import."""
    todo = [
        d
        for m, deps in graph.items()
        if m.split(".")[0] in ("envs", "train")
        for d in deps
        if d.split(".")[0] == "pse_jax"
    ]
    seen = set()
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(d for d in graph[m] if d.split(".")[0] == "pse_jax")
    return seen


def test_the_floor_holds_the_library_and_not_the_tools_on_top():
    base = floor(import_graph())
    assert FLOOR_INCLUDES <= base, (
        f"not imported by envs/ or train/: {sorted(FLOOR_INCLUDES - base)}"
    )
    assert not (ABOVE & base), (
        f"CLIs or tools pulled into the floor by envs/ or train/: {sorted(ABOVE & base)}"
    )


def test_no_import_points_back_up():
    graph = import_graph()
    base = floor(graph)
    up = [
        (m, d)
        for m in sorted(base)
        for d in sorted(graph[m])
        if d.split(".")[0] in ("envs", "train")
    ]
    up += [
        (m, d)
        for m in sorted(graph)
        if m.split(".")[0] == "envs"
        for d in sorted(graph[m])
        if d.split(".")[0] == "train"
    ]
    assert not up, f"imports back up (floor < envs < train < tools): {up}"


def test_the_import_graph_has_no_circle():
    graph = import_graph()
    # importing a package's module runs the package's __init__: those edges are not circles
    edges = {m: {d for d in deps if not m.startswith(d + ".")} for m, deps in graph.items()}
    state, path, circles = {}, [], []

    def visit(m):
        state[m] = "open"
        path.append(m)
        for d in sorted(edges[m]):
            if state.get(d) == "open":
                circles.append(path[path.index(d) :] + [d])
            elif d not in state:
                visit(d)
        path.pop()
        state[m] = "done"

    for m in sorted(edges):
        if m not in state:
            visit(m)
    assert not circles, f"import circles: {circles}"


def test_the_reader_sees_function_local_imports():
    """The checks above would pass vacuously if the reader missed imports inside functions."""
    graph = import_graph()
    assert (
        "train" in graph["pse_jax.experiment"]
    )  # ``from train import ALGORITHMS, algorithm`` in a function
    assert (
        "train.replay" in graph["pse_jax.memory"]
    )  # ``from train.replay import buffer_bytes`` in a function
    assert "envs.rollout" in graph["pse_jax.quantify"]
