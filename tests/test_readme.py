"""The README (the front door) and the pages it sends a reader to (the rooms) say what is true:
every stored result file they name is in the repository, their example errors are what the CLI
prints, every row of the behaviour table names a test that exists, every ``design.md §N`` cited
in the code or the docs is a section of docs/design.md, every relative link points to a file
(and heading) that exists, and the README stays a short page without dated history."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = {"results/x"}  # output folders in example commands, not stored results
ROOMS = [
    "docs/usage.md",
    "docs/tasks.md",
    "docs/behaviour.md",
    "docs/design.md",
    "results/README.md",
    "benchmarks/README.md",
    "CHANGELOG.md",
]
README_MAX_LINES = 250


def _docs() -> dict[str, str]:
    """README.md and every room, by their path relative to the repository."""
    paths = (
        ["README.md"]
        + ROOMS
        + [str(p.relative_to(ROOT)) for p in sorted((ROOT / "docs").glob("*.md"))]
    )
    return {p: (ROOT / p).read_text() for p in dict.fromkeys(paths) if (ROOT / p).exists()}


def test_the_rooms_exist():
    missing = [p for p in ["README.md"] + ROOMS if not (ROOT / p).exists()]
    assert not missing, f"pages the README's index names are missing: {missing}"


def test_every_result_path_in_the_readme_and_the_rooms_exists():
    """A ``results/...`` or ``benchmarks/results/...`` path named in a page exists, from the
    repository's root or (a relative link) from the page's own folder."""
    missing = []
    named = 0
    for page, text in _docs().items():
        paths = (
            set(re.findall(r"(?:benchmarks/)?results/[A-Za-z0-9_./=+-]*[A-Za-z0-9_]", text))
            - EXAMPLES
        )
        named += len(paths)
        here = (ROOT / page).parent
        missing += [
            f"{page}: {p}"
            for p in sorted(paths)
            if not (ROOT / p).exists() and not (here / p).exists()
        ]
    assert named, "the pages name no result files"
    assert not missing, f"pages point to result files that are not in the repository: {missing}"


def test_the_readme_names_its_headline_result_folders():
    text = (ROOT / "README.md").read_text()
    for sweep in ["wildlife-d4", "wildlife-c4", "navigation", "navigation-rough", "predator-prey"]:
        assert f"(results/sweeps/{sweep}/table.md)" in text, sweep


def test_the_docs_example_errors_are_what_the_cli_prints(capsys):
    """Each ``$ python -m pse_jax.train ...`` line of the README or a room followed by an
    ``error:`` line: the CLI exits with status 2 and prints exactly that line."""
    import shlex

    from pse_jax.train import main

    examples = []
    for text in _docs().values():
        lines = text.splitlines()
        examples += [
            (a[len("$ python -m pse_jax.train ") :], b)
            for a, b in zip(lines, lines[1:])
            if a.startswith("$ python -m pse_jax.train ") and b.startswith("error: ")
        ]
    assert len(examples) >= 3
    for args, expected in examples:
        assert main(shlex.split(args)) == 2, args
        assert capsys.readouterr().err.strip() == expected, args


def test_every_row_of_what_happens_when_names_a_test_that_exists():
    text = (ROOT / "docs/behaviour.md").read_text()
    section = text.split("## What happens when...", 1)[1].split("\n## ", 1)[0]
    rows = [
        ln
        for ln in section.splitlines()
        if ln.startswith("| ") and not ln.startswith(("| when", "|---"))
    ]
    assert len(rows) >= 30
    sources = "\n".join(p.read_text() for p in (ROOT / "tests").glob("test_*.py"))
    for row in rows:
        names = re.findall(r"(test_[a-z0-9_]+)`", row.split("|")[-2])
        assert names, row
        for name in names:
            assert f"def {name}(" in sources, (
                f"behaviour.md row names a test that does not exist: {name}"
            )


def test_the_readme_is_a_short_page_without_dated_history():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= README_MAX_LINES, (
        f"README.md has {len(text.splitlines())} lines"
    )
    dates = re.findall(r"20\d\d-\d\d-\d\d", text)
    assert not dates, f"README.md holds dates (history belongs in CHANGELOG.md): {dates}"
    hashes = re.findall(r"`[0-9a-f]{7,40}`", text)
    assert not hashes, f"README.md holds commit hashes: {hashes}"


def _design_sections() -> set[str]:
    """The section numbers of docs/design.md: ``## N. Title`` is §N, ``### N.M Title`` is §N.M."""
    text = (ROOT / "docs/design.md").read_text()
    return set(re.findall(r"^#{2,3} (\d+(?:\.\d+)?)\.? ", text, flags=re.M))


# "design.md §5", "`docs/design.md` §2", "[docs/design.md](docs/design.md) §4",
# "[design.md §13](...)"
_CITE = re.compile(r"design\.md`?\]?(?:\([^)\s]*\))?\s*§(\d+(?:\.\d+)?)")


def _python_files():
    skip = {
        ".git",
        ".venv",
        "venv",
        "runs",
        "node_modules",
        "build",
        "dist",
        "__pycache__",
        ".pytest_cache",
    }
    for path in ROOT.rglob("*.py"):
        parts = path.relative_to(ROOT).parts
        if not any(p in skip or p.startswith(".") for p in parts[:-1]):
            yield path


def test_every_design_section_cited_exists():
    sections = _design_sections()
    assert {"2", "5", "7", "11", "12", "13", "14", "15"} <= sections, sorted(sections, key=float)
    cited = {}
    for path in _python_files():
        for n in _CITE.findall(path.read_text(errors="replace")):
            cited.setdefault(n, str(path.relative_to(ROOT)))
    assert cited, "no design.md section cited in the code"
    for page, text in _docs().items():
        for n in _CITE.findall(text):
            cited.setdefault(n, page)
    for extra in ["results/sweeps/README.md"]:
        if (ROOT / extra).exists():
            for n in _CITE.findall((ROOT / extra).read_text()):
                cited.setdefault(n, extra)
    missing = {n: where for n, where in cited.items() if n not in sections}
    assert not missing, (
        f"design.md sections cited but not in docs/design.md (section: first citer): {missing}"
    )


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, markup and punctuation dropped,
    spaces to hyphens."""
    text = re.sub(
        r"[`*_]|\[([^\]]*)\]\([^)]*\)", lambda m: m.group(1) or "", heading.strip()
    ).lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(text: str) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for heading in re.findall(
        r"^#{1,6} (.+)$", re.sub(r"^```.*?^```", "", text, flags=re.M | re.S), flags=re.M
    ):
        slug = _slug(heading)
        out.add(slug if slug not in seen else f"{slug}-{seen[slug]}")
        seen[slug] = seen.get(slug, 0) + 1
    return out


def _without_code(text: str) -> str:
    text = re.sub(r"^```.*?^```", "", text, flags=re.M | re.S)
    return re.sub(r"`[^`\n]*`", "", text)


def test_relative_links_in_the_readme_and_the_rooms_point_to_files_that_exist():
    broken = []
    for page, text in _docs().items():
        here = (ROOT / page).parent
        for target in re.findall(r"\]\(([^)\s]+)\)", _without_code(text)):
            if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
                continue
            path, _, anchor = target.partition("#")
            file = (here / path).resolve() if path else ROOT / page
            if not file.exists():
                broken.append(f"{page}: {target}")
            elif anchor and file.suffix == ".md" and anchor not in _anchors(file.read_text()):
                broken.append(f"{page}: {target} (no such heading)")
    assert not broken, f"broken relative links: {broken}"
