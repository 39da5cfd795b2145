"""The headline table of results/README.md from the kept sweeps: per sweep and level, PSE's
difference to plain training and to naive augmentation in the mean return over training (the
area under the learning curve), at equal wall-clock training time, and in the final return,
each with its 95 % Welch interval (``pse_jax.stats``).

    python results/headline.py results/sweeps/wildlife-d4 results/sweeps/wildlife-c4 ...
        > results/headline.md
"""

from __future__ import annotations

import sys
from pathlib import Path

from pse_jax.stats import analyse, load_runs


def _diff(d) -> str:
    if d is None:
        return "—"
    mark = " (includes 0)" if d[1] <= 0.0 <= d[2] else ""
    return f"{d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}]{mark}"


def rows(sweep: Path, pse: str = "pse") -> list[str]:
    runs = load_runs([sweep])
    _, cells = analyse(runs, "none")
    _, vs_da = analyse(runs, "da")
    out = []
    for c in sorted((c for c in cells if c["variant"] == pse), key=lambda c: c["level"]):
        d = next(
            (
                x
                for x in vs_da
                if x["variant"] == pse and x["level"] == c["level"] and x["facet"] == c["facet"]
            ),
            {},
        )
        label = sweep.name + (f" ({c['facet']})" if c["facet"] else "")
        out.append(
            f"| {label} | {c['level']:g} | {_diff(c.get('area_diff'))} | "
            f"{_diff(d.get('area_diff'))} | {_diff(c.get('at_time_diff'))} | "
            f"{_diff(c.get('diff'))} |"
        )
    return out


def main(argv: list[str]) -> int:
    print(
        "| sweep | level | mean return over training: PSE − `none` | PSE − `da` | at equal time: "
        "PSE − `none` | final return: PSE − `none` |"
    )
    print("|---|---|---|---|---|---|")
    for arg in argv:
        for line in rows(Path(arg)):
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
