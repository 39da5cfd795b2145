"""Every stored result file the README points a reader to is in the repository."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = {"results/x"}  # output folders in example commands, not stored results


def test_every_result_path_in_the_readme_exists():
    text = (ROOT / "README.md").read_text()
    paths = set(re.findall(r"(?:benchmarks/)?results/[A-Za-z0-9_./-]*[A-Za-z0-9_]", text)) - EXAMPLES
    assert paths, "the README names no result files"
    missing = sorted(p for p in paths if not (ROOT / p).exists())
    assert not missing, f"README points to result files that are not in the repository: {missing}"


def test_the_readmes_example_errors_are_what_the_cli_prints(capsys):
    """Each ``$ python -m pse_jax.train ...`` line of the README followed by an ``error:`` line:
    the CLI exits with status 2 and prints exactly that line."""
    import shlex

    from pse_jax.train import main

    lines = (ROOT / "README.md").read_text().splitlines()
    examples = [(a[len("$ python -m pse_jax.train "):], b) for a, b in zip(lines, lines[1:])
                if a.startswith("$ python -m pse_jax.train ") and b.startswith("error: ")]
    assert len(examples) >= 3
    for args, expected in examples:
        assert main(shlex.split(args)) == 2, args
        assert capsys.readouterr().err.strip() == expected, args


def test_every_row_of_what_happens_when_names_a_test_that_exists():
    text = (ROOT / "README.md").read_text()
    section = text.split("## What happens when...", 1)[1].split("\n## ", 1)[0]
    rows = [ln for ln in section.splitlines() if ln.startswith("| ") and not ln.startswith(("| when", "|---"))]
    assert len(rows) >= 30
    sources = "\n".join(p.read_text() for p in (ROOT / "tests").glob("test_*.py"))
    for row in rows:
        names = re.findall(r"(test_[a-z0-9_]+)`", row.split("|")[-2])
        assert names, row
        for name in names:
            assert f"def {name}(" in sources, f"README row names a test that does not exist: {name}"
