"""``--help`` of the training-side commands: every option with its default and a one-line meaning.

The meaning is the comment written where the default is defined, not a second copy: the trailing
(or the preceding block) comment of a dataclass field (``RunConfig``, each algorithm's config,
``PSEConfig``) or of an env factory's parameter. ``field_meanings`` reads them from the source
with ``ast`` and ``tokenize``; ``options_text`` lays them out under the option groups of a
composed config. Nothing here starts a JAX backend or compiles.
"""

from __future__ import annotations

import ast
import inspect
import io
import textwrap
import tokenize


def _comments(source: str) -> dict[int, str]:
    """``{line number: comment text}`` of a source's comments (1-based, ``#`` stripped)."""
    found = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            text = tok.string.lstrip("#").strip()
            if not text.startswith(("noqa", "type:", "fmt:")):
                found[tok.start[0]] = text
    return found


def _meaning(comments: dict[int, str], lines: list[str], first: int, last: int) -> str:
    """The comment on lines ``first..last`` (a trailing one), else the block just above."""
    trailing = [comments[i] for i in range(first, last + 1) if i in comments]
    if trailing:
        return " ".join(trailing)
    block, i = [], first - 1
    while i >= 1 and i in comments and lines[i - 1].strip().startswith("#"):
        block.insert(0, comments[i])
        i -= 1
    return " ".join(block)


def field_meanings(obj) -> dict[str, str]:
    """``{name: meaning}`` of a dataclass's fields (its bases' too, the subclass winning) or of a
    function's parameters, from the comments beside them in the source."""
    meanings: dict[str, str] = {}
    owners = list(reversed(inspect.getmro(obj))) if inspect.isclass(obj) else [obj]
    for owner in owners:
        try:
            source = textwrap.dedent(inspect.getsource(owner))
        except (OSError, TypeError):  # builtins, object
            continue
        comments, lines = _comments(source), source.splitlines()
        tree = ast.parse(source).body[0]
        if isinstance(tree, ast.ClassDef):
            for node in tree.body:
                if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                    text = _meaning(comments, lines, node.lineno, node.end_lineno)
                    if text or node.target.id not in meanings:
                        meanings[node.target.id] = text
        elif isinstance(tree, ast.FunctionDef | ast.AsyncFunctionDef):
            args = tree.args.args + tree.args.kwonlyargs
            defaults = [None] * (len(tree.args.args) - len(tree.args.defaults))
            defaults += tree.args.defaults + tree.args.kw_defaults
            for arg, default in zip(args, defaults):
                end = (default or arg).end_lineno
                meanings[arg.arg] = _meaning(comments, lines, arg.lineno, end)
    return meanings


def _value(v) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, list | tuple):
        return "[" + ",".join(_value(x) for x in v) + "]"
    return str(v)


STYLES = (
    "Argument styles: train, sweep, evaluate and quantify take key=value (a config's options, "
    "Hydra's syntax); compare, stats, render and export read finished folders and take --flags."
)


def _section(title: str, rows: list[tuple[str, str]]) -> list[str]:
    width = min(36, max((len(r[0]) for r in rows), default=0))
    out = [title]
    for option, meaning in rows:
        if not meaning:
            out.append(f"  {option}")
        elif len(option) > width:
            out += [f"  {option}", f"  {'':<{width}}  {meaning}"]
        else:
            out.append(f"  {option:<{width}}  {meaning}")
    return out


def option_groups(conf: dict) -> list[tuple[str, list[tuple[str, str]]]]:
    """The options of a composed training config (``pse_jax.experiment.compose``) by group:
    ``[(group title, [(key=value as composed, meaning), ...]), ...]``."""
    from envs import core
    from pse_jax.experiment import RunConfig
    from pse_jax.pse import PSEConfig
    from train import ALGORITHMS, algorithm

    env_name, alg_name = conf["env"]["name"], conf["alg"]["name"]
    config_cls, _ = algorithm(alg_name)
    parts = [
        (
            "run options",
            "",
            {k: v for k, v in conf.items() if k not in ("env", "alg", "pse")},
            field_meanings(RunConfig),
        ),
        (
            f"env options (env={env_name}; env= one of {', '.join(core.registered())})",
            "env.",
            {k: v for k, v in conf["env"].items() if k != "name"},
            field_meanings(core.factory(env_name)),
        ),
        (
            f"alg options (alg={alg_name}; alg= one of {', '.join(ALGORITHMS)})",
            "alg.",
            {k: v for k, v in conf["alg"].items() if k != "name"},
            field_meanings(config_cls),
        ),
        (
            f"pse options (pse={conf['pse']['mode']}; pse= none, da or pse)",
            "pse.",
            conf["pse"],
            field_meanings(PSEConfig),
        ),
    ]
    return [
        (title, [(f"{prefix}{k}={_value(v)}", meanings.get(k, "")) for k, v in values.items()])
        for title, prefix, values, meanings in parts
    ]


def options_text(conf: dict) -> str:
    """Every option of a composed training config in its group, with the value it has here and
    its meaning."""
    return "\n\n".join("\n".join(_section(t, rows)) for t, rows in option_groups(conf))


def missing_meanings(conf: dict) -> list[str]:
    """The options of ``conf`` that have no meaning to show (the completeness test's)."""
    return [o for _, rows in option_groups(conf) for o, meaning in rows if not meaning]


LAUNCH_HELP = """launch options (several processes, one job: docs/cluster.md; not config)
  dist.coordinator=HOST:PORT       process 0's address (with srun or mpirun: found by JAX)
  dist.num_processes=N             processes in the job
  dist.process_id=I                this process's number, 0 to N-1
  dist.timeout=300                 seconds to wait for the coordinator and the peers"""


def help_text(doc: str, argv: list[str], sweep: bool = False) -> str:
    """A training-side command's ``--help``: its docstring, then every option composed with
    ``argv`` (``--help env=formation alg=qmix`` shows formation's and QMIX's)."""
    from pse_jax.distributed import split_launch
    from pse_jax.experiment import compose

    rest, _ = split_launch(argv)
    conf = compose([a for a in rest if not a.startswith(("resume=", "--cfg"))])
    lists = "; any option may list values (a,b,c or range(0,10,3))" if sweep else ""
    return "\n\n".join(
        [
            doc.strip(),
            f"Options: key=value (values as composed here{lists}). `--help env=formation "
            "alg=qmix` shows another env's and algorithm's; `--cfg` prints the composed config. "
            + STYLES,
            options_text(conf),
            LAUNCH_HELP,
        ]
    )


def quantify_help(doc: str, argv: list[str]) -> str:
    """``python -m pse_jax.quantify --help``: its docstring, its own options and the env's."""
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    from envs import core
    from pse_jax.experiment import compose

    conf = compose(argv, "quantify")
    node = OmegaConf.get_type(ConfigStore.instance().repo["quantify.yaml"].node)
    own = {k: v for k, v in conf.items() if k != "env"}
    env_name = conf["env"]["name"]
    env_rows = field_meanings(core.factory(env_name))
    blocks = [
        _section(
            "quantify options",
            [(f"{k}={_value(v)}", field_meanings(node).get(k, "")) for k, v in own.items()],
        ),
        _section(
            f"env options (env={env_name}; env= one of {', '.join(core.registered())})",
            [
                (f"env.{k}={_value(v)}", env_rows.get(k, ""))
                for k, v in conf["env"].items()
                if k != "name"
            ],
        ),
    ]
    return "\n\n".join(
        [doc.strip(), "Options: key=value. " + STYLES, *("\n".join(b) for b in blocks)]
    )


def dataclass_help(title: str, cls) -> str:
    """One section of a dataclass's options with their defaults and meanings."""
    import dataclasses

    meanings = field_meanings(cls)
    rows = [
        (f"{f.name}={_value(f.default)}", meanings.get(f.name, "")) for f in dataclasses.fields(cls)
    ]
    return "\n".join(_section(title, rows))
