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
