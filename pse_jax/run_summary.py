"""A trained cell's ``summary.json`` and curves (from its ``metrics.csv``), and the lines the
train CLI prints from it."""

from __future__ import annotations

import os
from pathlib import Path


def write_summaries(
    group, random_metrics: list[dict], totals, loads: list, buffer_bytes
) -> list[dict]:
    """Each cell's curves and ``summary.json`` from its ``metrics.csv``; ``-> summaries``.
    ``group``: the compiled group (``pse_jax.fit``), ``totals`` its timing totals over every
    segment, ``loads`` (``fit.ChunkLoads``) the load average, seconds and CPU seconds of this
    segment's chunks."""
    from pse_jax.runs import CURVES_FILE, plot_curves

    summaries = []
    for cell, folder, rand in zip(group.cells, group.folders, random_metrics):
        conf = cell.exp.conf
        rows = folder.read_metrics()
        plot_curves(
            [(f"{conf['alg']['name']} pse={conf['pse']['mode']}", rows)],
            group.metric_names,
            folder.path / CURVES_FILE,
            rand,
        )
        summary = cell_summary(group, conf, folder, rows, rand, totals, loads, buffer_bytes)
        folder.write_summary(summary)
        summaries.append(summary)
    return summaries


STARVED = 1 / 3  # a chunk below this part of the run's usual CPU per second was starved


def cpu_share(loads) -> dict:
    """How much CPU this segment's chunks got: the CPU seconds per second of the median chunk,
    and the share of the training time spent in chunks that got less than ``STARVED`` of the
    run's usual (its 90th-percentile chunk's) CPU per second."""
    import numpy as np

    seconds = np.asarray(loads.seconds, np.float64)
    rate = np.asarray(loads.cpu_seconds, np.float64) / np.maximum(seconds, 1e-9)
    starved = rate < STARVED * np.percentile(rate, 90)
    return {
        "cpu_per_second_median": float(np.median(rate)),
        "starved_time_share": float(seconds[starved].sum() / max(seconds.sum(), 1e-9)),
        "of": "this segment's chunks",
    }


def cell_summary(group, conf, folder, rows, rand, totals, loads, buffer_bytes) -> dict:
    """One cell's ``summary.json``: final metrics, the random policy's, timings and where its
    files are."""
    import numpy as np

    from envs.core import bounds_of
    from pse_jax.runs import CURVES_FILE, final_stats, software_versions

    seeds, runs, metric_names = group.seeds, group.runs, group.metric_names
    total_updates, steps_per_update = group.total_updates, group.exp.alg.steps_per_update
    train_time, compile_time = totals.train_time, totals.compile_time
    summary = {
        "env": conf["env"]["name"],
        "alg": conf["alg"]["name"],
        "pse": conf["pse"]["mode"],
        "noise": conf["env"].get("noise"),
        "seeds": seeds,
        "updates": total_updates,
        "env_steps_per_seed": total_updates * steps_per_update,
        "task_metric": group.exp.env.task_metric or None,
        "final": {
            k: final_stats(rows, k, bounds=bounds_of(group.exp.env, k)) for k in metric_names
        },
        "final_is": (
            "mean over the last 10% of updates per seed, then mean, std and 95% t-interval "
            "over seeds"
        ),
        "random_policy": {k: rand[k] for k in metric_names},
        "compiled_runs": runs,
        "wall_time_s": train_time + compile_time,
        "compile_time_s": compile_time,
        "train_time_s": train_time,
        # processes that trained it (a resumed run: more than 1); times are their sums
        "segments": totals.segments,
        "env_steps_per_s": totals.steps_done / train_time if train_time > 0 else None,
        "load_average_1m": {
            "mean": float(np.mean(loads.load)),
            "max": float(np.max(loads.load)),
            "cores": os.cpu_count(),
            "of": "this segment's chunks",
        }
        if loads
        else None,
        "cpu_share": cpu_share(loads) if loads else None,
        "replay_buffer_bytes_per_seed": buffer_bytes,
        "run_dir": str(folder.path),
        "checkpoint": str(group.store.path / "checkpoints"),
        "curves": str(folder.path / CURVES_FILE),
        "software": software_versions(),
    }
    if runs > seeds:
        summary["compiled_with"] = (
            f"{len(group.cells)} cells x {seeds} seeds in one compiled call; timings are the "
            "group's"
        )
    return summary


def print_summary(summary: dict, names: list[str], out) -> None:
    from pse_jax.intervals import MIN_SEEDS, format_interval

    seeds = summary["seeds"]
    print(
        f"\nresult (mean over {seeds} seeds [95 % interval]; random policy for comparison)",
        file=out,
    )
    for k in names:
        f = summary["final"][k]
        low, high = f.get("ci95", (float("nan"), float("nan")))
        print(
            f"  {k:<16} {f['mean']:9.3f} {format_interval(low, high)}   random "
            f"{summary['random_policy'][k]:9.3f}",
            file=out,
        )
    if seeds < MIN_SEEDS:
        print(
            f"  ({seeds} seed{'s' if seeds > 1 else ''}: a 95 % interval needs {MIN_SEEDS} or more "
            "to mean anything; train with seeds=8 to compare variants)",
            file=out,
        )
    rate = summary["env_steps_per_s"]
    print(
        f"  {summary['env_steps_per_seed']:,} env steps per seed x {summary['seeds']} seeds in "
        f"{summary['wall_time_s']:.0f}s ({summary['compile_time_s']:.0f}s compile)"
        + (f", {rate:,.0f} env steps/s" if rate else " (nothing left to train)"),
        file=out,
    )
    print(f"  summary    {Path(summary['run_dir']) / 'summary.json'}", file=out)
    print(f"  curves     {summary['curves']}", file=out)
    print(f"  checkpoint {summary['checkpoint']}", file=out, flush=True)
