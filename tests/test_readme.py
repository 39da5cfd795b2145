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
