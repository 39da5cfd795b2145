"""``python -m pse_jax.compare RUN|SWEEP [...] [--out FIG]``: one figure and one table from run
folders and sweep folders (a sweep stands for all its cells).

Curves are the mean over seeds with a 95 % t band; the table shows each run's final numbers
(mean over seeds [95 % t-interval], ``pse_jax.intervals``) and its speed. Runs of different envs
may be mixed: each metric panel and column holds the runs that log it, and the random-policy
line is drawn only when every run shares one env.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pse_jax.intervals import mean_interval
from pse_jax.runs import RunFolder, plot_curves

SWEEP_FILE = "sweep.yaml"


def run_folders(path: Path) -> list[tuple[str, Path]]:
    """``[(label, run folder)]`` of a run folder, or of every cell of a sweep folder."""
    if (path / SWEEP_FILE).exists():
        import yaml

        cells = yaml.safe_load((path / SWEEP_FILE).read_text())["cells"]
        return [(f"{path.name}/{c['name']}", path / "cells" / c["name"]) for c in cells]
    return [(path.name, path)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pse_jax.compare", description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run folders (python -m pse_jax.train) or sweep folders (python -m pse_jax.sweep)")
    parser.add_argument("--out", default="comparison.png", help="figure path (default: comparison.png)")
    args = parser.parse_args(argv)
    out_dir = Path(args.out).parent
    if not out_dir.is_dir():
        print(f"error: --out {args.out}: its folder {out_dir} does not exist", file=sys.stderr)
        return 2

    loaded = []
    for arg in args.runs:
        for label, path in run_folders(Path(arg)):
            folder = RunFolder(path)
            if not (folder.path / "summary.json").exists():
                print(f"error: {path} has no summary.json (not a finished run or sweep folder)", file=sys.stderr)
                return 2
            loaded.append((label, folder.read_summary(), folder.read_metrics()))

    keys = []
    for _, summary, _ in loaded:  # every metric any run has, in first-seen order
        keys += [k for k in summary["final"] if k not in keys]
    envs = {summary["env"] for _, summary, _ in loaded}
    baselines = loaded[0][1]["random_policy"] if len(envs) == 1 else None
    plot_curves([(name, rows) for name, _, rows in loaded], keys, args.out, baselines)

    width = max(40, max(len(name) for name, _, _ in loaded) + 2)
    print(f"{'run':<{width}}" + "".join(f"{k:>30}" for k in keys) + f"{'n':>4}{'env steps/s':>14}")
    for name, summary, _ in loaded:
        cells = ""
        for k in keys:
            if k in summary["final"]:
                m, lo, hi = mean_interval(summary["final"][k]["per_seed"])
                cells += f"{f'{m:.3f} [{lo:.3f}, {hi:.3f}]':>30}"
            else:
                cells += f"{'—':>30}"
        rate = summary.get("env_steps_per_s") or float("nan")
        print(f"{name:<{width}}{cells}{summary['seeds']:>4}{rate:>14,.0f}")
    if baselines:
        print(f"{'random policy':<{width}}" + "".join(f"{baselines[k]:>30.3f}" if k in baselines else f"{'—':>30}" for k in keys))
    else:
        print(f"(runs of {len(envs)} envs: {', '.join(sorted(envs))}; random policies in each run's summary.json)")
    print("final: mean over the last 10 % of updates per seed; [95 % t-interval over seeds]")
    print(f"figure: {Path(args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
