"""Comparisons as statistics: 95 % intervals over seeds, differences to a baseline, and env
steps to a threshold, from finished run folders.

``python -m pse_jax.stats ROOT [ROOT ...] --out DIR`` reads every run folder under the roots,
groups them by env, noise level and PSE variant, and writes

* ``cells.csv``: one row per run and seed — final return, final task metric, env steps to the
  threshold;
* ``table.md``: per cell the mean final return with its 95 % interval and ``n``, the env steps
  to the threshold (mean and interval; seeds that never reach it count as the full budget, and
  how many did is shown), and the difference to ``pse=none`` at the same env and level with its
  interval, marked when the interval includes zero;
* ``levels.png``: final return against noise level, one line per variant, 95 % bands.

Intervals: Student-t for a mean over seeds, Welch's t for a difference of two means
(``scipy.stats``), both at 95 %. With 8 seeds a t interval is the standard choice for
roughly symmetric per-seed finals; a bootstrap would be no better founded at that size.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from pse_jax.pse import PSEConfig
from pse_jax.runs import RunFolder, final_stats, per_seed

CONFIDENCE = 0.95
THRESHOLD_SHARE = 0.9  # of the way from the random policy to the best variant's final return
SMOOTH_UPDATES = 5  # trailing mean over updates before the threshold is looked for
TASK_METRIC = {"wildlife": "capture", "cooperative_navigation": "landmarks_covered", "predator_prey": "touches"}


def mean_interval(x, confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """``(mean, low, high)``: the Student-t interval of the mean of ``x`` (nan bounds for n < 2)."""
    from scipy import stats

    x = np.asarray(x, np.float64)
    m = float(x.mean())
    if x.size < 2 or np.all(x == x[0]):
        return m, (m if x.size > 1 else math.nan), (m if x.size > 1 else math.nan)
    lo, hi = stats.ttest_1samp(x, 0.0).confidence_interval(confidence)
    return m, float(lo), float(hi)


def difference_interval(x, y, confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """``(mean(x) - mean(y), low, high)``: Welch's t interval of a difference of two means."""
    from scipy import stats

    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    d = float(x.mean() - y.mean())
    if np.all(x == x[0]) and np.all(y == y[0]):
        return d, d, d
    lo, hi = stats.ttest_ind(x, y, equal_var=False).confidence_interval(confidence)
    return d, float(lo), float(hi)


def steps_to_threshold(steps, values, threshold: float, smooth: int = SMOOTH_UPDATES):
    """Per seed, the first env step at which the trailing mean of ``smooth`` updates of
    ``values [seeds, updates]`` reaches ``threshold``; ``nan`` where it never does. Updates with no
    finished episode (nan) count as not reaching it."""
    values = np.asarray(values, np.float64)
    windows = np.lib.stride_tricks.sliding_window_view(
        np.pad(values, ((0, 0), (smooth - 1, 0)), constant_values=np.nan), smooth, axis=1
    )  # [seeds, updates, smooth]; the first updates' windows are padded with nan
    counts = np.arange(values.shape[1]) + 1
    full = np.minimum(counts, smooth)
    with np.errstate(invalid="ignore"):
        trailing = np.nansum(windows, axis=-1) / full
    gaps = np.isnan(windows).sum(-1) > (smooth - full)  # a real update without an episode
    hit = (trailing >= threshold) & ~gaps
    first = np.argmax(hit, axis=1)
    return np.where(hit.any(axis=1), np.asarray(steps, np.float64)[first], np.nan)


# ----------------------------------------------------------------------------------------------
# Run folders
# ----------------------------------------------------------------------------------------------


def variant(conf: dict) -> str:
    """The PSE variant of a run config: ``none``, ``da``, ``fixed`` (PSE at a fixed consistency
    weight, the supplement's), ``adaptive`` (the default ``pse=pse``; ``-fade<x>``, ``-scale<x>``
    when those differ from the defaults) or ``transformed`` (the ratio ablation of fixed PSE),
    with ``-gru`` for a recurrent policy. Fields a config leaves out take ``PSEConfig``'s
    defaults."""
    pse = conf["pse"]
    name = pse["mode"]
    if name == "pse":
        name = "adaptive" if pse.get("weight", PSEConfig.weight) == "adaptive" else "fixed"
    if name == "adaptive":
        fade = pse.get("fade", PSEConfig.fade)
        if fade != PSEConfig.fade:
            name += f"-fade{fade:g}"
        if pse.get("adaptive_scale", PSEConfig.adaptive_scale) != PSEConfig.adaptive_scale:
            name += f"-scale{pse['adaptive_scale']:g}"
    if pse.get("ratio", "behaviour") == "transformed" and name != "none":
        name = "transformed" if name == "fixed" else f"{name}-transformed"
    if conf["alg"].get("recurrent"):
        name += "-gru"
    return name


def load_runs(roots) -> list[dict]:
    """Every finished run folder (with ``summary.json``) under ``roots``."""
    import yaml

    runs = []
    for root in roots:
        for summary in sorted(Path(root).glob("**/summary.json")):
            folder = RunFolder(summary.parent)
            conf = yaml.safe_load((folder.path / "config.yaml").read_text())
            runs.append({
                "name": folder.path.name, "env": conf["env"]["name"], "level": float(conf["env"].get("noise", 0)),
                "variant": variant(conf), "rows": folder.read_metrics(), "summary": folder.read_summary(),
                "alg": conf["alg"]["name"], "total_steps": int(conf["total_steps"]),
            })
    return runs


def analyse(runs: list[dict], baseline: str = "none") -> tuple[list[dict], list[dict]]:
    """``(per-seed rows, per-cell rows)`` for runs grouped by ``(env, alg, level)``."""
    groups = defaultdict(list)
    for r in runs:
        groups[(r["env"], r["alg"], r["level"])].append(r)
    seed_rows, cells = [], []
    for (env, alg, level), members in sorted(groups.items()):
        metric = TASK_METRIC.get(env)
        finals = {r["variant"]: np.asarray(final_stats(r["rows"], "episode_return")["per_seed"]) for r in members}
        rand = members[0]["summary"]["random_policy"]["episode_return"]
        best = max(float(np.mean(v)) for v in finals.values())
        threshold = rand + THRESHOLD_SHARE * (best - rand)
        base = finals.get(baseline)
        for r in members:
            steps, values = per_seed(r["rows"], "episode_return")
            reach = steps_to_threshold(steps, values, threshold)
            budget = float(steps[-1])
            reach_filled = np.where(np.isnan(reach), budget, reach)
            task = final_stats(r["rows"], metric)["per_seed"] if metric and metric in r["rows"][0] else [math.nan] * len(reach)
            final = finals[r["variant"]]
            for s in range(len(final)):
                seed_rows.append({
                    "env": env, "alg": alg, "level": level, "variant": r["variant"], "seed": s,
                    "final_return": final[s], f"final_{metric or 'metric'}": task[s], "steps_to_threshold": reach[s],
                })
            cell = {
                "env": env, "alg": alg, "level": level, "variant": r["variant"], "n": len(final),
                "return": mean_interval(final), "threshold": threshold, "steps": mean_interval(reach_filled),
                "reached": int(np.sum(~np.isnan(reach))), "budget": budget,
                "task_metric": metric, "task": mean_interval(task) if metric else None,
                "steps_per_s": r["summary"].get("env_steps_per_s"),
            }
            if base is not None and r["variant"] != baseline:
                cell["diff"] = difference_interval(final, base)
            cells.append(cell)
    return seed_rows, cells


ORDER = ("none", "da", "fixed", "transformed", "adaptive")


def _order(v: str) -> tuple:
    head = v.split("-")[0]
    return (ORDER.index(head) if head in ORDER else len(ORDER), v)


def format_table(cells: list[dict], baseline: str = "none") -> str:
    """Markdown: one table per env and algorithm."""
    fmt = lambda t, d=3: f"{t[0]:.{d}f} [{t[1]:.{d}f}, {t[2]:.{d}f}]"  # noqa: E731
    out = []
    by_env = defaultdict(list)
    for c in cells:
        by_env[(c["env"], c["alg"])].append(c)
    for (env, alg), cs in by_env.items():
        metric = cs[0]["task_metric"]
        out.append(f"### {env}, {alg}\n")
        out.append(
            f"| level | variant | n | final return [95 % CI] | {metric or 'task metric'} [95 % CI] | "
            f"env steps to threshold [95 % CI] (reached) | difference to `{baseline}` [95 % CI] | env steps/s |"
        )
        out.append("|---|---|---|---|---|---|---|---|")
        for c in sorted(cs, key=lambda c: (c["level"], _order(c["variant"]))):
            if "diff" in c:
                d = c["diff"]
                zero = d[1] <= 0.0 <= d[2]
                diff = f"{d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}]" + (" (includes 0)" if zero else "")
            else:
                diff = "—"
            steps = f"{c['steps'][0] / 1e3:.1f}k [{c['steps'][1] / 1e3:.1f}k, {c['steps'][2] / 1e3:.1f}k] ({c['reached']}/{c['n']})"
            task = fmt(c["task"]) if c["task"] else "—"
            rate = f"{c['steps_per_s']:,.0f}" if c["steps_per_s"] else "—"
            out.append(
                f"| {c['level']:g} | `{c['variant']}` | {c['n']} | {fmt(c['return'])} | {task} | {steps} | {diff} | {rate} |"
            )
        thresholds = sorted({(c["level"], round(c["threshold"], 3)) for c in cs})
        out.append(
            "\nThreshold per level (random policy + 90 % of the way to the best variant's final return): "
            + ", ".join(f"{lv:g}: {t}" for lv, t in thresholds)
            + ". Seeds that never reach it count as the full budget.\n"
        )
    return "\n".join(out)


def plot_levels(cells: list[dict], path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = sorted({(c["env"], c["alg"]) for c in cells})
    fig, axes = plt.subplots(1, len(envs), figsize=(5 * len(envs), 3.6), squeeze=False)
    for ax, (env, alg) in zip(axes[0], envs):
        cs = [c for c in cells if c["env"] == env and c["alg"] == alg]
        for v in sorted({c["variant"] for c in cs}, key=_order):
            pts = sorted((c["level"], c["return"]) for c in cs if c["variant"] == v)
            lv = [p[0] for p in pts]
            m, lo, hi = (np.array([p[1][i] for p in pts]) for i in range(3))
            (line,) = ax.plot(lv, m, marker="o", label=v)
            ax.fill_between(lv, lo, hi, color=line.get_color(), alpha=0.15)
        ax.set_title(f"{env} ({alg})")
        ax.set_xlabel("noise level")
        ax.set_ylabel("final return (95 % CI over seeds)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pse_jax.stats", description=__doc__.splitlines()[0])
    parser.add_argument("roots", nargs="+", help="folders holding finished run folders (searched recursively)")
    parser.add_argument("--out", required=True, help="folder for cells.csv, table.md and levels.png")
    parser.add_argument("--baseline", default="none", help="variant the differences are taken to (default: none)")
    args = parser.parse_args(argv)
    runs = load_runs(args.roots)
    if not runs:
        print(f"error: no finished run folder (with summary.json) under {', '.join(args.roots)}", file=sys.stderr)
        return 2
    seed_rows, cells = analyse(runs, args.baseline)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lead = ["env", "alg", "level", "variant", "seed"]
    fields = lead + sorted({k for r in seed_rows for k in r} - set(lead))
    with open(out / "cells.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, restval="")
        writer.writeheader()
        writer.writerows(seed_rows)
    table = format_table(cells, args.baseline)
    (out / "table.md").write_text(table)
    plot_levels(cells, out / "levels.png")
    print(table)
    print(f"{len(runs)} runs | {out / 'cells.csv'} | {out / 'table.md'} | {out / 'levels.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
