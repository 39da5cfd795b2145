"""``python -m pse_jax.compare RUN|SWEEP [...] [--out FIG]``: one figure and one table from run
folders and sweep folders (a sweep stands for all its cells).

Curves are the mean over seeds with a 95 % t band; the table shows each run's final numbers
(mean over seeds [95 % t-interval], ``pse_jax.intervals``) and its speed. Runs of different envs
may be mixed: each metric panel and column holds the runs that log it, and the random-policy
line is drawn only when every run shares one env.

A second table compares the return curves with ``--baseline`` (default: the first run) among the
runs of its env: the mean return over training (the area under the curve), the env steps to the
threshold (the random policy's return plus 90 % of the way to the best run's final return), the
return at equal wall-clock training time (the shortest training of those runs, per run: a
compiled group's clock over its runs) and the final return, each with its 95 % interval and its
difference to the baseline (Welch), marked when the interval includes 0 (``pse_jax.stats``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pse_jax.cli import run_command
from pse_jax.errors import UsageError
from pse_jax.intervals import format_interval, mean_interval
from pse_jax.options_help import STYLES
from pse_jax.runs import RunFolder, plot_curves

SWEEP_FILE = "sweep.yaml"


def run_folders(path: Path) -> list[tuple[str, Path]]:
    """``[(label, run folder)]`` of a run folder, or of every cell of a sweep folder."""
    if (path / SWEEP_FILE).exists():
        import yaml

        cells = yaml.safe_load((path / SWEEP_FILE).read_text())["cells"]
        return [(f"{path.name}/{c['name']}", path / "cells" / c["name"]) for c in cells]
    return [(path.name, path)]


def _main(argv) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m pse_jax.compare", description=__doc__.splitlines()[0], epilog=STYLES
    )
    parser.add_argument(
        "runs",
        nargs="+",
        help="run folders (python -m pse_jax.train) or sweep folders (python -m pse_jax.sweep)",
    )
    parser.add_argument(
        "--out", default="comparison.png", help="figure path (default: comparison.png)"
    )
    parser.add_argument(
        "--baseline",
        default=None,
        help="the run the differences are taken to (a label as printed; default: the first run)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    args = parser.parse_args(argv)
    out_dir = Path(args.out).parent
    if not out_dir.is_dir():
        raise UsageError(f"--out {args.out}: its folder {out_dir} does not exist")
    if Path(args.out).exists() and not args.overwrite:
        raise UsageError(
            f"--out {args.out} exists: pass --overwrite to replace it, or pick another path"
        )

    loaded = []
    for arg in args.runs:
        for label, path in run_folders(Path(arg)):
            folder = RunFolder(path)
            if not (folder.path / "summary.json").exists():
                raise UsageError(f"{path} has no summary.json (not a finished run or sweep folder)")
            loaded.append((label, folder.read_summary(), folder.read_metrics()))

    from pse_jax.stats import differences

    differ = differences(
        {
            what: [s.get(key) for _, s, _ in loaded]
            for what, key in (
                ("env", "env"),
                ("algorithm", "alg"),
                ("env steps per seed", "env_steps_per_seed"),
            )
        }
    )
    if differ:
        print(
            f"warning: the runs differ in {differ}: their differences are not PSE's alone",
            file=sys.stderr,
        )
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
                final = summary["final"][k]
                m, lo, hi = mean_interval(final["per_seed"], bounds=final.get("range"))
                cells += f"{f'{m:.3f} ' + format_interval(lo, hi):>30}"
            else:
                cells += f"{'—':>30}"
        rate = summary.get("env_steps_per_s") or float("nan")
        print(f"{name:<{width}}{cells}{summary['seeds']:>4}{rate:>14,.0f}")
    if baselines:
        print(
            f"{'random policy':<{width}}"
            + "".join(f"{baselines[k]:>30.3f}" if k in baselines else f"{'—':>30}" for k in keys)
        )
    else:
        print(
            f"(runs of {len(envs)} envs: {', '.join(sorted(envs))}; random policies in each run's "
            "summary.json)"
        )
    print("final: mean over the last 10 % of updates per seed; [95 % t-interval over seeds]")
    labels = [name for name, _, _ in loaded]
    baseline = args.baseline or labels[0]
    if baseline not in labels:
        raise UsageError(f"--baseline {baseline!r} is none of the runs: {', '.join(labels)}")
    print()
    print(curve_table(loaded, baseline))
    print(f"figure: {Path(args.out)}")


def main(argv=None) -> int:
    return run_command(lambda: _main(argv))


def curve_table(loaded: list[tuple[str, dict, list[dict]]], baseline: str) -> str:
    """The return curves of the runs of the baseline's env against the baseline's, as text."""
    import math

    import numpy as np

    from pse_jax.intervals import NO_INTERVAL, difference_interval
    from pse_jax.runs import final_stats, per_seed
    from pse_jax.stats import (
        THRESHOLD_SHARE,
        area_under_curve,
        run_clock,
        shared_machine,
        steps_to_threshold,
        value_at_time,
    )

    env = next(summary["env"] for name, summary, _ in loaded if name == baseline)
    same = [
        (name, summary, rows) for name, summary, rows in loaded if summary["env"] == env and rows
    ]
    finals = {
        name: np.asarray(final_stats(rows, "episode_return")["per_seed"]) for name, _, rows in same
    }
    rand = same[0][1]["random_policy"]["episode_return"]
    threshold = rand + THRESHOLD_SHARE * (max(float(np.nanmean(f)) for f in finals.values()) - rand)
    clocks = {name: run_clock(rows, summary) for name, summary, rows in same}
    budget = (
        min(c[-1] for c in clocks.values())
        if all(c is not None for c in clocks.values())
        else math.nan
    )
    measures = {}
    budget_steps = max(float(per_seed(rows, "episode_return")[0][-1]) for _, _, rows in same)
    for name, _summary, rows in same:
        steps, values = per_seed(rows, "episode_return")
        reach = steps_to_threshold(steps, values, threshold)
        measures[name] = {
            "area": area_under_curve(values),
            "steps": np.where(np.isnan(reach), float(steps[-1]), reach),
            "at_time": value_at_time(values, clocks[name], budget)
            if not math.isnan(budget)
            else None,
            "final": finals[name],
        }
    width = max(12, max(len(name) for name, _, _ in same) + 2)
    heads = [
        ("area", "mean return over training"),
        ("steps", "env steps to threshold"),
        ("at_time", "return at equal time"),
        ("final", "final return"),
    ]
    lines = [
        f"{env}: differences to {baseline} [95 % Welch interval]",
        f"{'run':<{width}}" + "".join(f"{h:>46}" for _, h in heads),
    ]
    for name, summary, _ in same:
        cells = ""
        for key, _ in heads:
            x, base = measures[name][key], measures[baseline][key]
            if x is None:
                cells += f"{'—':>46}"
                continue
            m, lo, hi = mean_interval(x, bounds=(0, budget_steps) if key == "steps" else None)
            if math.isnan(lo):
                text = f"{m:.3f} [{NO_INTERVAL}]"
            elif key != "steps":
                text = f"{m:.3f} [{lo:.3f}, {hi:.3f}]"
            else:
                text = f"{m / 1e3:.1f}k [{lo / 1e3:.1f}k, {hi / 1e3:.1f}k]"
            if name != baseline:
                d, dlo, dhi = difference_interval(x, base)
                scale, unit = (1e3, "k") if key == "steps" else (1.0, "")
                text += (
                    f" {d / scale:+.3g}{unit} [{dlo / scale:+.3g}{unit}, {dhi / scale:+.3g}{unit}]"
                    + ("*" if dlo <= 0 <= dhi else "")
                )
            cells += f"{text:>46}"
        lines.append(
            f"{name:<{width}}{cells}" + ("  (machine shared)" if shared_machine(summary) else "")
        )
    lines.append(
        f"threshold {threshold:.3f}; * the difference's interval includes 0; "
        + (
            f"equal time {budget:.1f} s of training per run"
            if not math.isnan(budget)
            else "equal time: not every run logged its clock (wall_time_s)"
        )
    )
    other = sorted({summary["env"] for _, summary, _ in loaded} - {env})
    if other:
        lines.append(
            f"(runs of {', '.join(other)} are not compared with {baseline}, a run of {env})"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
