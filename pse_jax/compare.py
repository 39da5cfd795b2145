"""``python -m pse_jax.compare RUN [RUN ...] [--out FIG]``: one figure and one table from run folders.

Curves are the mean over seeds with a +-1 std band; the table shows each run's final numbers
from its ``summary.json`` (mean +- std over seeds) and its speed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pse_jax.runs import RunFolder, plot_curves


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pse_jax.compare", description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run folders written by python -m pse_jax.train")
    parser.add_argument("--out", default="comparison.png", help="figure path (default: comparison.png)")
    args = parser.parse_args(argv)

    loaded = []
    for path in args.runs:
        folder = RunFolder(path)
        if not (folder.path / "summary.json").exists():
            print(f"error: {path} has no summary.json (not a finished run folder)", file=sys.stderr)
            return 2
        loaded.append((folder.path.name, folder.read_summary(), folder.read_metrics()))

    keys = list(loaded[0][1]["final"])
    plot_curves([(name, rows) for name, _, rows in loaded], keys, args.out, loaded[0][1]["random_policy"])
    header = f"{'run':<40}" + "".join(f"{k:>22}" for k in keys) + f"{'env steps/s':>14}"
    print(header)
    for name, summary, _ in loaded:
        cells = "".join(f"{summary['final'][k]['mean']:>13.3f} ± {summary['final'][k]['std']:<6.3f}" for k in keys)
        rate = summary.get("env_steps_per_s") or float("nan")
        print(f"{name:<40}{cells}{rate:>14,.0f}")
    rand = loaded[0][1]["random_policy"]
    print(f"{'random policy':<40}" + "".join(f"{rand[k]:>13.3f}{'':9}" for k in keys))
    print(f"figure: {Path(args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
