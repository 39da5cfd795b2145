"""Comparisons as statistics: 95 % intervals over seeds, differences to a baseline, and env
steps to a threshold, from finished run folders.

``python -m pse_jax.stats ROOT [ROOT ...] --out DIR`` reads every run folder under the roots
(a sweep kept under ``results/sweeps/`` is read from its small files: each cell's summary and
config, and the rows of its tidy ``metrics.csv.gz``), groups them by env, noise level and
PSE variant, and writes

* ``cells.csv``: one row per run and seed — final return, final task metric, env steps to the
  threshold;
* ``table.md``: per cell the mean final return with its 95 % interval and ``n``, the env steps
  to the threshold (mean and interval; seeds that never reach it count as the full budget, and
  how many did is shown), and the difference to ``pse=none`` at the same env and level with its
  interval, marked when the interval includes zero;
* ``levels.png``: final return against noise level, one line per variant, 95 % bands;
* ``curves.png``: learning curves, one panel per level, 95 % bands;
* with ``--metrics capture,episode_length``: ``levels_<key>.png`` and ``curves_<key>.png`` of
  those logged keys as well.
* with ``--eval greedy-episodes32-seed0``: ``eval.md``, the runs' evaluations of that name
  (``python -m pse_jax.evaluate`` writes ``<run>/eval/<name>.json``), each metric with its 95 %
  interval and its difference to the baseline.
* with ``--vary alg.explore_std``: that field's value is part of the variant
  (``none-explore_std0.3``), so that settings are compared (``--baseline none-explore_std0.1``)
  instead of being told apart as facets.

Runs of one env and algorithm whose configs differ in more than the noise level and the PSE
variant (``env.group``, ``env.noise_mean``, a network size) are told apart by a *facet* naming
those fields (``group=d4``), so that only like is compared with like.

Intervals (``pse_jax.intervals``): Student-t for a mean over seeds, Welch's t for a difference of
two means (``scipy.stats``), both at 95 %.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

from pse_jax.cli import run_command
from pse_jax.errors import UsageError
from pse_jax.experiment import flatten
from pse_jax.intervals import (  # noqa: F401 (re-exported)
    CONFIDENCE,
    NO_INTERVAL,
    band,
    curve,
    difference_interval,
    mean_interval,
)
from pse_jax.options_help import STYLES
from pse_jax.pse import PSEConfig
from pse_jax.runs import RunFolder, final_stats, per_seed

THRESHOLD_SHARE = 0.9  # of the way from the random policy to the best variant's final return
SMOOTH_UPDATES = 5  # trailing mean over updates before the threshold is looked for


def task_metric(summary: dict) -> str | None:
    """The env's task metric a run logged, from its summary (which names it; an older summary
    lists it in ``"final"`` between the return and the episode length), so that kept sweeps are
    read without importing the envs (MJX)."""
    if "task_metric" in summary:
        return summary["task_metric"]
    extra = [k for k in summary.get("final", {}) if k not in ("episode_return", "episode_length")]
    return extra[0] if extra else None


def steps_to_threshold(steps, values, threshold: float, smooth: int = SMOOTH_UPDATES):
    """Per seed, the first env step at which the mean of the last ``smooth`` updates that
    finished an episode (fewer at the start) of ``values [seeds, updates]`` reaches ``threshold``;
    ``nan`` where it never does. Updates with no finished episode (``nan``) are skipped: on a task
    whose episodes outlast an update (formation change: one in four updates ends episodes) a
    window of consecutive updates would always hold one."""
    values = np.asarray(values, np.float64)
    steps = np.asarray(steps, np.float64)
    reach = np.full(values.shape[0], np.nan)
    for seed, row in enumerate(values):
        finished = ~np.isnan(row)
        done = row[finished]
        if done.size == 0:
            continue
        sums = np.cumsum(done)
        sums[smooth:] -= sums[:-smooth]
        trailing = sums / np.minimum(np.arange(done.size) + 1, smooth)
        hit = np.flatnonzero(trailing >= threshold)
        if hit.size:
            reach[seed] = steps[finished][hit[0]]
    return reach


def area_under_curve(values) -> np.ndarray:
    """Per seed, the mean of ``values [seeds, updates]`` over training (the area under the
    learning curve over the budget), skipping updates that finished no episode (``nan``)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(np.asarray(values, np.float64), axis=1)


CLOCK = (
    "wall_time_s"  # metrics.csv: the compiled group's training seconds by the end of each update
)


def run_clock(rows: list[dict], summary: dict) -> np.ndarray | None:
    """Training seconds per run by the end of each update, ``[updates]``: the group's clock
    (``wall_time_s``, shared by the group's runs) over the runs it trained together
    (``compiled_runs``), so that variants trained in groups of different sizes compare fairly;
    ``None`` for a run logged before the clock was."""
    if not rows or CLOCK not in rows[0] or rows[0][CLOCK] in ("", None):
        return None
    _, clock = per_seed(rows, CLOCK)
    return np.asarray(clock[0], np.float64) / max(1, int(summary.get("compiled_runs", 1)))


def value_at_time(values, clock, budget: float, tail: float = 0.1) -> np.ndarray:
    """Per seed, the value reached with ``budget`` training seconds: the mean of ``values [seeds,
    updates]`` over the updates whose ``clock [updates]`` falls in ``((1 - tail) budget, budget]``
    (the final return's last 10 %, on the clock), or at the last update by ``budget`` when none
    does; ``nan`` when the run's first update took longer than ``budget``."""
    values, clock = np.asarray(values, np.float64), np.asarray(clock, np.float64)
    inside = (clock > (1 - tail) * budget) & (clock <= budget * (1 + 1e-9))
    if not inside.any():
        before = np.flatnonzero(clock <= budget * (1 + 1e-9))
        if before.size == 0:
            return np.full(values.shape[0], np.nan)
        inside = np.zeros_like(inside)
        inside[before[-1]] = True
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(values[:, inside], axis=1)


STARVED_SHARE = (
    0.1  # a run that spent more than this part of its training starved shared the machine
)


def shared_machine(summary: dict) -> bool:
    """The run's training shared the machine: its mean 1-minute load average, sampled after
    every chunk, exceeded the cores by a quarter (a run alone keeps about every core busy), or
    it spent more than ``STARVED_SHARE`` of its training in chunks that got under a third of its
    usual CPU per second (``cpu_share``: other work held the cores while it ran at a lower
    priority, which the load average does not show)."""
    load = summary.get("load_average_1m") or {}
    cpu = summary.get("cpu_share") or {}
    busy = bool(load) and load["mean"] > 1.25 * max(1, load.get("cores") or 1)
    return busy or cpu.get("starved_time_share", 0.0) > STARVED_SHARE


# ----------------------------------------------------------------------------------------------
# Run folders
# ----------------------------------------------------------------------------------------------


def variant(conf: dict) -> str:
    """The PSE variant of a run config, in the words of the options that made it: ``none``,
    ``da``, ``pse`` (the default ``pse=pse``: adaptive per-element trust), with ``-weight<w>``
    for a fixed consistency weight (``pse.weight=0.1``, the supplement's; ``-linear`` /
    ``-cosine`` for its schedule), ``-fade<x>``, ``-scale<x>`` (``pse.adaptive_scale``),
    ``-local`` (``pse.trust=local``), ``-images<K>`` (``-imagesall``) and ``-floor<x>`` where
    those differ from the defaults, ``-transformed`` for ``pse.ratio=transformed``; ``-gru``
    for a recurrent policy and ``-mpn`` / ``-eqmpn`` / ``-rpp`` for a message-passing network
    (``none-eqmpn`` is EQ-MPN alone; ``-rpp<lambda>`` when ``alg.rpp_penalty`` is not the
    default). Fields a config leaves out take ``PSEConfig``'s defaults, except that a run saved
    before ``pse.images`` and ``pse.floor`` existed (it read every element's image) keeps the
    label it had, also once a resume has written their old values into its config
    (``images=all``, ``floor=0``, ``replay=images``: that rule, chosen today, has the same
    label). Tables written before these labels say ``adaptive`` for ``pse`` under the defaults
    of their day, ``fixed`` for ``pse-weight0.1`` (results/README.md)."""
    pse = conf["pse"]
    name = pse["mode"]
    adaptive = name == "pse" and pse.get("weight") in ("adaptive", None)  # None: pse's default
    if name == "pse" and not adaptive:
        name += f"-weight{float(pse['weight']):g}"
        schedule = pse.get("schedule", PSEConfig.schedule)
        if schedule != PSEConfig.schedule:
            name += f"-{schedule}"
    if adaptive:
        fade = pse.get("fade", PSEConfig.fade)
        if fade != PSEConfig.fade:
            name += f"-fade{fade:g}"
        if pse.get("adaptive_scale", PSEConfig.adaptive_scale) != PSEConfig.adaptive_scale:
            name += f"-scale{pse['adaptive_scale']:g}"
        if pse.get("trust", PSEConfig.trust) != PSEConfig.trust:
            name += f"-{pse['trust']}"
    # the rule of runs saved before these options (every image, no floor, every image stored),
    # also after a resume filled them in, keeps the label those runs had
    old_rule = (pse.get("images"), pse.get("floor"), pse.get("replay")) == ("all", 0.0, "images")
    if name != "none" and "images" in pse and pse["images"] != PSEConfig.images and not old_rule:
        name += f"-images{pse['images']}"
    if (
        adaptive
        and pse.get("floor", PSEConfig.floor) not in (PSEConfig.floor, None)
        and "floor" in pse
        and not old_rule
    ):
        name += f"-floor{pse['floor']:g}"
    if pse.get("ratio", "behaviour") == "transformed" and name != "none":
        name += "-transformed"
    if conf["alg"].get("recurrent"):
        name += "-gru"
    if conf["alg"].get("network", "mlp") != "mlp":
        name += f"-{conf['alg']['network']}"
    if conf["alg"].get("network") == "rpp":
        from train.mappo import MAPPOConfig

        penalty = conf["alg"].get("rpp_penalty", MAPPOConfig.rpp_penalty)
        if penalty != MAPPOConfig.rpp_penalty:
            name += f"{penalty:g}"
    return name


# Config fields that never make a facet: the variant (pse.*, alg.recurrent, alg.network), the level,
# and options that do not change what is trained. A name ending in "." covers a section; any other
# is one field (``env.noise`` is the level, ``env.noise_mean`` may be a facet).
NOT_FACETS = (
    "pse.",
    "alg.recurrent",
    "alg.network",
    "alg.rpp_penalty",
    "env.noise",
    "out",
    "resume",
    "progress",
    "compile_cache",
    "checkpoint_every",
    "vmap_runs",
    "logger",
)


def _not_facet(key: str) -> bool:
    return any(key.startswith(f) if f.endswith(".") else key == f for f in NOT_FACETS)


def with_defaults(conf: dict, cache: dict) -> dict:
    """``conf`` flattened, with the fields a newer version added (absent from an older run's
    saved config) filled in at their defaults for its env, algorithm and PSE mode: an older run
    is the default's run of that field, not a config of its own."""
    from pse_jax.experiment import UsageError, compose

    choice = (conf["env"]["name"], conf["alg"]["name"], conf.get("pse", {}).get("mode", "none"))
    if choice not in cache:
        try:
            cache[choice] = flatten(
                compose([f"env={choice[0]}", f"alg={choice[1]}", f"pse={choice[2]}"])
            )
        except UsageError:  # a name this version no longer knows: compare the saved fields only
            cache[choice] = {}
    return {**cache[choice], **flatten(conf)}


def facets(confs: list[dict], level_key: str = "env.noise", vary: str | None = None) -> list[str]:
    """Per config, the fields besides level and variant (and ``vary``) in which it differs from
    the other configs of its env and algorithm, as ``"group=d4, hidden=(64, 64)"``
    (``""`` when none)."""
    cache: dict = {}
    flat = [with_defaults(c, cache) for c in confs]
    by_task = defaultdict(list)
    for i, f in enumerate(flat):
        by_task[(f["env.name"], f["alg.name"])].append(i)
    out = [""] * len(confs)
    for members in by_task.values():
        keys = sorted({k for i in members for k in flat[i]})
        varying = [
            k
            for k in keys
            if k not in (level_key, vary)
            and not _not_facet(k)
            and len({repr(flat[i].get(k)) for i in members}) > 1
        ]
        for i in members:
            out[i] = ", ".join(f"{k.split('.')[-1]}={flat[i].get(k)}" for k in varying)
    return out


def unfinished_runs(roots) -> list[Path]:
    """Run folders under ``roots`` (a ``config.yaml``) that have no ``summary.json`` yet: still
    training, or stopped; ``load_runs`` leaves them out."""
    found = []
    for root in roots:
        root = Path(root)
        for config in (
            [root / "config.yaml"]
            if (root / "config.yaml").exists()
            else sorted(root.glob("**/config.yaml"))
        ):
            if not (config.parent / "summary.json").exists():
                found.append(config.parent)
    return found


def load_runs(roots, level_key: str = "env.noise", vary: str | None = None) -> list[dict]:
    """Every finished run folder (with ``summary.json``) under ``roots`` (a path to one run
    folder is fine too). ``vary``: a config field (``alg.explore_std``) whose value becomes part
    of the variant (``none-explore_std0.3``), so that runs differing in it are compared with each
    other rather than kept apart as facets."""
    import yaml

    runs = []
    for root in roots:
        found = [Path(root) / "summary.json"] if (Path(root) / "summary.json").exists() else []
        for summary in found or sorted(Path(root).glob("**/summary.json")):
            runs.append(
                run_record(
                    summary.parent,
                    yaml.safe_load((summary.parent / "config.yaml").read_text()),
                    level_key,
                )
            )
    if vary:
        cache: dict = {}
        for r in runs:
            value = with_defaults(r["conf"], cache).get(vary)
            if value is None:
                raise ValueError(f"--vary {vary}: {r['path']} has no such config field")
            shown = (
                f"{value:g}"
                if isinstance(value, (int, float)) and not isinstance(value, bool)
                else value
            )
            r["variant"] += f"-{vary.split('.')[-1]}{shown}"
    for r, facet in zip(runs, facets([r["conf"] for r in runs], level_key, vary)):
        r["facet"] = facet
    return disambiguate(runs)


def kept_rows(cell: Path) -> list[dict]:
    """The metrics rows of one cell of a sweep kept under ``results/`` (``cells/<cell>/`` holds only
    its config and summary; the rows are in the sweep's tidy ``metrics.csv.gz``, two levels up),
    without the tidy file's ``cell`` and swept-field columns; ``[]`` when ``cell`` is not laid out
    that way."""
    import gzip

    import yaml

    from pse_jax.runs import _number

    sweep = cell.parent.parent
    tidy, record = sweep / "metrics.csv.gz", sweep / "sweep.yaml"
    if cell.parent.name != "cells" or not (tidy.exists() and record.exists()):
        return []
    drop = {"cell", *yaml.safe_load(record.read_text()).get("swept", [])}
    with gzip.open(tidy, "rt", newline="") as f:
        return [
            {k: _number(v) for k, v in row.items() if k not in drop}
            for row in csv.DictReader(f)
            if row["cell"] == cell.name
        ]


def run_record(path: Path, conf: dict, level_key: str = "env.noise") -> dict:
    """What ``analyse`` needs of one run folder, or of one cell of a sweep kept under ``results/``
    (its facet is set by the caller)."""
    folder = RunFolder(path)
    level = flatten(conf).get(level_key, 0)
    return {
        "name": folder.path.name,
        "env": conf["env"]["name"],
        "level": float(level if level is not None else math.nan),
        "variant": variant(conf),
        "rows": folder.read_metrics() or kept_rows(folder.path),
        "summary": folder.read_summary(),
        "alg": conf["alg"]["name"],
        "total_steps": int(conf["total_steps"]),
        "conf": conf,
        "facet": "",
        "path": folder.path,
    }


def disambiguate(runs: list[dict]) -> list[dict]:
    """Runs that would land in the same table row (same env, alg, facet, level and variant) get
    their folder name added to the variant, rather than being silently merged."""
    seen = defaultdict(list)
    for r in runs:
        seen[(r["env"], r["alg"], r["facet"], r["level"], r["variant"])].append(r)
    for same in seen.values():
        if len(same) > 1:
            for r in same:
                r["variant"] = f"{r['variant']} ({r['name']})"
    return runs


def analyse(runs: list[dict], baseline: str = "none", metrics=()) -> tuple[list[dict], list[dict]]:
    """``(per-seed rows, per-cell rows)`` for runs grouped by ``(env, alg, facet, level)``; each
    cell's ``"metrics"`` holds the final value's mean interval of every logged
    key in ``metrics``."""
    groups = defaultdict(list)
    for r in runs:
        groups[(r["env"], r["alg"], r.get("facet", ""), r["level"])].append(r)
    seed_rows, cells = [], []
    for (env, alg, facet, level), members in sorted(groups.items()):
        metric = task_metric(members[0]["summary"])
        finals = {
            r["variant"]: np.asarray(final_stats(r["rows"], "episode_return")["per_seed"])
            for r in members
        }
        rand = members[0]["summary"]["random_policy"]["episode_return"]
        with warnings.catch_warnings():  # a variant none of whose seeds finished an episode: nan
            warnings.simplefilter("ignore", RuntimeWarning)
            means = [float(np.nanmean(v)) for v in finals.values()]
        best = max((m for m in means if not math.isnan(m)), default=math.nan)
        threshold = rand + THRESHOLD_SHARE * (best - rand)
        base = finals.get(baseline)
        curves = {r["variant"]: per_seed(r["rows"], "episode_return") for r in members}
        clocks = {r["variant"]: run_clock(r["rows"], r["summary"]) for r in members}
        timed = [c[-1] for c in clocks.values() if c is not None]
        time_budget = (
            min(timed) if len(timed) == len(clocks) else math.nan
        )  # every variant's clock, or none
        areas = {v: area_under_curve(vals) for v, (_, vals) in curves.items()}
        reaches = {}
        for v, (steps, vals) in curves.items():
            reach = steps_to_threshold(steps, vals, threshold)
            reaches[v] = (reach, np.where(np.isnan(reach), float(steps[-1]), reach))
        at_time = {
            v: (
                value_at_time(curves[v][1], clocks[v], time_budget)
                if not math.isnan(time_budget)
                else np.full(len(finals[v]), np.nan)
            )
            for v in curves
        }
        for r in members:
            steps, values = curves[r["variant"]]
            reach, reach_filled = reaches[r["variant"]]
            budget = float(steps[-1])
            task = (
                final_stats(r["rows"], metric)["per_seed"]
                if metric and metric in r["rows"][0]
                else [math.nan] * len(reach)
            )
            final = finals[r["variant"]]
            for s in range(len(final)):
                seed_rows.append(
                    {
                        "env": env,
                        "alg": alg,
                        "facet": facet,
                        "level": level,
                        "variant": r["variant"],
                        "seed": s,
                        "final_return": final[s],
                        f"final_{metric or 'metric'}": task[s],
                        "steps_to_threshold": reach[s],
                        "mean_return": areas[r["variant"]][s],
                        "return_at_equal_time": at_time[r["variant"]][s],
                    }
                )
            cell = {
                "env": env,
                "alg": alg,
                "facet": facet,
                "level": level,
                "variant": r["variant"],
                "n": len(final),
                "return": mean_interval(final),
                "threshold": threshold,
                "steps": mean_interval(reach_filled, bounds=(0, budget)),
                "reached": int(np.sum(~np.isnan(reach))),
                "budget": budget,
                "task_metric": metric,
                "task": mean_interval(task, bounds=metric_range(r, metric)) if metric else None,
                "steps_per_s": r["summary"].get("env_steps_per_s"),
                "name": r["name"],
                "metrics": {
                    k: mean_interval(
                        final_stats(r["rows"], k)["per_seed"], bounds=metric_range(r, k)
                    )
                    for k in metrics
                },
                "area": mean_interval(areas[r["variant"]]),
                "time_budget": time_budget,
                "at_time": mean_interval(at_time[r["variant"]])
                if not math.isnan(time_budget)
                else None,
                "shared_machine": shared_machine(r["summary"]),
            }
            if base is not None and r["variant"] != baseline:
                cell["diff"] = difference_interval(final, base)
                cell["area_diff"] = difference_interval(areas[r["variant"]], areas[baseline])
                cell["steps_diff"] = difference_interval(reach_filled, reaches[baseline][1])
                if cell["at_time"] is not None:
                    cell["at_time_diff"] = difference_interval(
                        at_time[r["variant"]], at_time[baseline]
                    )
            cells.append(cell)
    return seed_rows, cells


ORDER = ("none", "da", "pse")


def default_baseline(variants) -> str:
    """The variant differences are taken to: plain training (``none``), or where every run has
    another network, the plain run of it (``none-mpn``)."""
    variants = set(variants)
    return (
        "none"
        if "none" in variants
        else next((v for v in sorted(variants) if v.startswith("none-")), "none")
    )


def _order(v: str) -> tuple:
    head = v.split("-")[0]
    return (ORDER.index(head) if head in ORDER else len(ORDER), v)


def differences(fields: dict[str, list]) -> str:
    """``"env (a, b); total_steps (1000, 2000)"``: the fields whose values differ across runs
    (``{field: [value per run]}``), for a warning; empty when they all agree."""
    return "; ".join(
        f"{what} ({', '.join(sorted(map(str, set(values))))})"
        for what, values in fields.items()
        if len(set(values)) > 1
    )


def metric_range(run: dict, metric: str):
    """The range of ``metric`` its run's ``summary.json`` records (``None``: none recorded, as in
    summaries written before ranges were)."""
    final = run["summary"].get("final", {}).get(metric, {})
    return tuple(final["range"]) if final.get("range") else None


def _interval(t, scale: float = 1.0, unit: str = "", sign: bool = False) -> str:
    """``mean [low, high]`` to 3 decimals (``scale``/``unit``: ``1e3``/``"k"`` to 1), or the mean
    and why there is no interval (fewer than ``MIN_SEEDS`` seeds)."""
    f = (lambda x: f"{x / scale:{'+' if sign else ''}.1f}{unit}") if unit else None
    f = f or (lambda x: f"{x:{'+' if sign else ''}.3f}")
    if math.isnan(t[1]) or math.isnan(t[2]):
        return f"{f(t[0])} [{NO_INTERVAL}]"
    return f"{f(t[0])} [{f(t[1])}, {f(t[2])}]"


def _difference(d, scale: float = 1.0, unit: str = "") -> str:
    """A signed difference with its interval, marked when the interval includes zero."""
    return _interval(d, scale, unit, sign=True) + (" (includes 0)" if d[1] <= 0.0 <= d[2] else "")


def format_table(cells: list[dict], baseline: str = "none") -> str:
    """Markdown: one table per env and algorithm. Each of the four measures of a learning curve
    comes with its difference to ``baseline`` (Welch's 95 % interval, marked when it includes 0):
    the mean return over training (the area under the curve), the env steps to the threshold,
    the return reached at equal wall-clock training time, and the final return."""
    out = []
    by_env = defaultdict(list)
    for c in cells:
        by_env[(c["env"], c["alg"], c.get("facet", ""))].append(c)
    for (env, alg, facet), cs in by_env.items():
        metric = cs[0]["task_metric"]
        out.append(f"### {env}, {alg}" + (f", {facet}" if facet else "") + "\n")
        out.append(
            "| level | variant | n | mean return over training [95 % CI] | difference to "
            f"`{baseline}` | env steps to threshold [95 % CI] (reached) | difference | return at "
            "equal time [95 % CI] | difference | final return [95 % CI] | difference | final "
            f"{metric or 'task metric'} [95 % CI] | env steps/s |"
        )
        out.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for c in sorted(cs, key=lambda c: (c["level"], _order(c["variant"]))):
            diff = lambda k: _difference(c[k]) if k in c else "—"  # noqa: E731
            steps = f"{_interval(c['steps'], 1e3, 'k')} ({c['reached']}/{c['n']})"
            steps_diff = _difference(c["steps_diff"], 1e3, "k") if "steps_diff" in c else "—"
            at_time = _interval(c["at_time"]) if c.get("at_time") is not None else "—"
            task = _interval(c["task"]) if c["task"] else "—"
            rate = (
                (f"{c['steps_per_s']:,.0f}" + (" †" if c.get("shared_machine") else ""))
                if c["steps_per_s"]
                else "—"
            )
            out.append(
                f"| {c['level']:g} | `{c['variant']}` | {c['n']} | {_interval(c['area'])} | "
                f"{diff('area_diff')} | {steps} | {steps_diff} | {at_time} | "
                f"{diff('at_time_diff')} | {_interval(c['return'])} | {diff('diff')} | {task} | "
                f"{rate} |"
            )
        thresholds = sorted({c["level"]: round(c["threshold"], 3) for c in cs}.items())
        budgets = sorted({c["level"]: c.get("time_budget", math.nan) for c in cs}.items())
        out.append(
            "\nThreshold per level (random policy + 90 % of the way to the best variant's final "
            "return): "
            + ", ".join(f"{lv:g}: {t}" for lv, t in thresholds)
            + ". Seeds that never reach it count as the full budget."
        )
        if any(not math.isnan(t) for _, t in budgets):
            out.append(
                "Equal time per level (the shortest training among the variants, in seconds per "
                "run: a compiled group's clock over the runs it trains together): "
                + ", ".join(f"{lv:g}: {t:.1f}" for lv, t in budgets)
                + "; the return there is the mean over the updates in its last 10 %."
            )
        else:
            out.append(
                "Return at equal time: not every variant logged its clock (`wall_time_s`, runs "
                "made before it existed)."
            )
        if any(c.get("shared_machine") for c in cs):
            out.append(
                "† trained while the machine was shared (mean load above 1.25 x the cores, or over "
                "a tenth of its training starved of CPU by other work): its times, and the "
                "comparison at equal time, are of a busier machine."
            )
        out.append("")
    return "\n".join(out)


def _panels(cells: list[dict]) -> list[tuple]:
    return sorted({(c["env"], c["alg"], c.get("facet", "")) for c in cells})


def _title(panel: tuple) -> str:
    env, alg, facet = panel
    return f"{env} ({alg})" + (f"\n{facet}" if facet else "")


def plot_levels(
    cells: list[dict], path, level_name: str = "noise level", key: str | None = None
) -> None:
    """Final return (or the final value of ``key``, one of ``analyse``'s ``metrics``) against the
    level, one line per variant with its 95 % band, one panel per env, algorithm and facet."""
    from matplotlib.figure import Figure  # not pyplot: the host's backend stays as it is

    panels = _panels(cells)
    fig = Figure(figsize=(5 * len(panels), 3.8))
    axes = fig.subplots(1, len(panels), squeeze=False)
    for ax, panel in zip(axes[0], panels):
        cs = [c for c in cells if (c["env"], c["alg"], c.get("facet", "")) == panel]
        for v in sorted({c["variant"] for c in cs}, key=_order):
            pts = sorted(
                (c["level"], c["metrics"][key] if key else c["return"])
                for c in cs
                if c["variant"] == v
            )
            lv = [p[0] for p in pts]
            m, lo, hi = (np.array([p[1][i] for p in pts]) for i in range(3))
            (line,) = ax.plot(lv, m, marker="o", label=v)
            ax.fill_between(lv, lo, hi, color=line.get_color(), alpha=0.15)
        ax.set_title(_title(panel), fontsize=10)
        ax.set_xlabel(level_name)
        ax.set_ylabel(f"final {(key or 'return').replace('_', ' ')} (95 % CI over seeds)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


CURVE_COLUMNS = 6  # plot_level_curves: panels per row
CURVE_LEVELS = 36  # plot_level_curves: levels drawn at most


def plot_level_curves(
    runs: list[dict], path, key: str = "episode_return", level_name: str = "noise"
) -> None:
    """Learning curves: one row per env, algorithm and facet, one panel per level, one line per
    variant (mean over seeds with its 95 % band)."""
    from matplotlib.figure import Figure  # not pyplot: the host's backend stays as it is

    panels = _panels(runs)
    every = sorted({r["level"] for r in runs})
    # a readable figure whatever the grid: at most CURVE_COLUMNS panels a row (more levels wrap
    # onto further rows) and CURVE_LEVELS levels, evenly spaced (every level is in table.md)
    pick = np.unique(np.linspace(0, len(every) - 1, min(len(every), CURVE_LEVELS)).round())
    levels = [every[int(i)] for i in pick]
    cols = min(len(levels), CURVE_COLUMNS)
    wraps = -(-len(levels) // cols)  # rows per panel
    fig = Figure(figsize=(3.6 * cols, 3.0 * len(panels) * wraps))
    axes = fig.subplots(
        len(panels) * wraps,
        cols,
        squeeze=False,
        sharey="row",
    )
    for i in range(len(panels)):  # the cells of each panel's last row that no level fills
        for k in range(len(levels), wraps * cols):
            axes[i * wraps + k // cols][k % cols].set_visible(False)
    if len(levels) < len(every):
        fig.suptitle(f"{len(levels)} of {len(every)} levels, evenly spaced (all in table.md)")
    for i, panel in enumerate(panels):
        for j, level in enumerate(levels):
            ax = axes[i * wraps + j // cols][j % cols]
            members = [
                r
                for r in runs
                if (r["env"], r["alg"], r.get("facet", "")) == panel and r["level"] == level
            ]
            for r in sorted(members, key=lambda r: _order(r["variant"])):
                if not r["rows"] or key not in r["rows"][0]:
                    continue
                steps, values = per_seed(r["rows"], key)
                steps, mean, low, high = curve(steps, values)
                (line,) = ax.plot(steps, mean, label=r["variant"], lw=1.2)
                ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.15)
            ax.set_title(
                f"{_title(panel).splitlines()[0]}, {level_name} {level:g}"
                + (f"\n{panel[2]}" if panel[2] else ""),
                fontsize=9,
            )
            ax.set_xlabel("env steps per seed")
            ax.grid(alpha=0.3)
            if j % cols == 0:
                ax.set_ylabel(key.replace("_", " "))
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def write_report(
    runs: list[dict],
    out: Path,
    baseline: str = "none",
    level_name: str = "noise level",
    extra_fields: dict | None = None,
    levels_file: str = "levels.png",
    metrics=(),
) -> str:
    """``cells.csv``, ``table.md``, ``levels_file`` and ``curves.png`` of ``runs`` in ``out``, and
    ``levels_<key>.png`` and ``curves_<key>.png`` for each logged key in ``metrics``;
    ``extra_fields``: per run name, columns added to its ``cells.csv`` rows (a sweep's swept
    fields). Returns the table."""
    missing = [k for k in metrics if any(r["rows"] and k not in r["rows"][0] for r in runs)]
    if missing:
        raise ValueError(f"metric {missing[0]!r} is not in every run's metrics.csv")
    seed_rows, cells = analyse(runs, baseline, metrics)
    if extra_fields:
        names = {
            (r["env"], r["alg"], r.get("facet", ""), r["level"], r["variant"]): r["name"]
            for r in runs
        }
        for row in seed_rows:
            row.update(
                extra_fields.get(
                    names[(row["env"], row["alg"], row["facet"], row["level"], row["variant"])], {}
                )
            )
    out.mkdir(parents=True, exist_ok=True)
    lead = ["env", "alg", "facet", "level", "variant", "seed"]
    fields = lead + sorted({k for r in seed_rows for k in r} - set(lead))
    with open(out / "cells.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, restval="")
        writer.writeheader()
        writer.writerows(seed_rows)
    table = format_table(cells, baseline)
    (out / "table.md").write_text(table)
    plot_levels(cells, out / levels_file, level_name)
    plot_level_curves(runs, out / "curves.png", level_name=level_name.replace(" level", ""))
    for key in metrics:
        plot_levels(cells, out / f"levels_{key}.png", level_name, key)
        plot_level_curves(runs, out / f"curves_{key}.png", key, level_name.replace(" level", ""))
    return table


def eval_table(runs: list[dict], name: str, baseline: str = "none") -> str | None:
    """Markdown of the evaluations ``eval/<name>.json`` that ``python -m pse_jax.evaluate`` wrote
    in the runs' folders (``name`` as ``greedy-episodes32-seed0``): per env, algorithm and facet,
    for each level and metric, every variant's mean over seeds with its 95 % interval and its
    difference to ``baseline`` at the same level (Welch's interval), marked when the interval
    includes zero. Runs without that file are left out; ``None`` when none has it."""
    import json

    from pse_jax.runs import find_evaluation

    files = [(r, find_evaluation(Path(r["path"]), name)) for r in runs]
    found = [(r, json.loads(path.read_text())) for r, path in files if path is not None]
    if not found:
        return None
    out = []
    by_task = defaultdict(list)
    for r, record in found:
        by_task[(r["env"], r["alg"], r.get("facet", ""))].append((r, record))
    for (env, alg, facet), members in by_task.items():
        first = members[0][1]
        out.append(f"### {env}, {alg}" + (f", {facet}" if facet else "") + f": `{name}`\n")
        out.append(
            f"{first['policy']} policy, {first['episodes_per_seed']} episodes per seed, mean over "
            "a seed's episodes, then over seeds\n"
        )
        out.append(
            f"| level | metric | variant | n | mean [95 % CI] | difference to `{baseline}` "
            "[95 % CI] |"
        )
        out.append("|---|---|---|---|---|---|")
        levels = sorted({r["level"] for r, _ in members})
        metrics = [k for k in first["per_seed"] if k != "episode_length"]
        for level in levels:
            at = sorted(
                ((r["variant"], rec["per_seed"]) for r, rec in members if r["level"] == level),
                key=lambda v: _order(v[0]),
            )
            base = dict(at).get(baseline)
            for metric in metrics:
                for v, per in at:
                    if metric not in per:
                        continue
                    diff = "—"
                    if base is not None and v != baseline and metric in base:
                        diff = _difference(difference_interval(per[metric], base[metric]))
                    out.append(
                        f"| {level:g} | {metric} | `{v}` | {len(per[metric])} | "
                        f"{_interval(mean_interval(per[metric]))} | {diff} |"
                    )
        out.append("")
    return "\n".join(out)


def _main(argv) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m pse_jax.stats", description=__doc__.splitlines()[0], epilog=STYLES
    )
    parser.add_argument(
        "roots", nargs="+", help="folders holding finished run folders (searched recursively)"
    )
    parser.add_argument(
        "--out", required=True, help="folder for cells.csv, table.md, levels.png and curves.png"
    )
    parser.add_argument(
        "--baseline",
        default=None,
        help="variant the differences are taken to (default: none, "
        "or the plain run of the runs' network, e.g. none-mpn)",
    )
    parser.add_argument(
        "--metrics",
        default="",
        help="logged keys, comma-separated, that also get a levels_<key>.png "
        "and a curves_<key>.png (e.g. capture,episode_length)",
    )
    parser.add_argument(
        "--eval",
        default="",
        help="also eval.md: the evaluations eval/<NAME>.json of "
        "python -m pse_jax.evaluate in the run folders (e.g. greedy-episodes32-seed0)",
    )
    parser.add_argument(
        "--vary",
        default=None,
        help="a config field whose values are compared as variants "
        "(e.g. alg.explore_std: none-explore_std0.3 against none-explore_std0.1)",
    )
    args = parser.parse_args(argv)
    skipped = unfinished_runs(args.roots)
    if skipped:
        print(
            f"skipped {len(skipped)} unfinished run folder(s) (no summary.json yet): "
            f"{', '.join(map(str, skipped[:3]))}{' ...' if len(skipped) > 3 else ''}",
            file=sys.stderr,
        )
    if (Path(args.out) / "sweep.yaml").exists():
        raise UsageError(
            f"--out {args.out} is a sweep folder (its cells.csv and table.md are the sweep's "
            f"own): write elsewhere, e.g. --out {Path(args.out) / 'metrics'}"
        )
    metrics = tuple(k for k in args.metrics.split(",") if k)
    try:
        runs = load_runs(args.roots, vary=args.vary)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if not runs:
        raise UsageError(
            f"no finished run folder (with summary.json) under {', '.join(args.roots)}"
        )
    empty = [r["name"] for r in runs if not r["rows"]]
    if empty:
        raise UsageError(
            f"{empty[0]} has a summary.json but no metrics.csv rows, and is not a cell of a "
            "kept sweep (cells/<cell>/ beside the sweep's sweep.yaml and metrics.csv.gz)"
        )
    differ = differences(
        {
            "env": [r["env"] for r in runs],
            "algorithm": [r["alg"] for r in runs],
            "total_steps": [r["total_steps"] for r in runs],
        }
    )
    if differ:  # each gets tables of its own (env, algorithm) or facets (budget); said anyway
        print(f"warning: the runs differ in {differ}", file=sys.stderr)
    variants = sorted({r["variant"] for r in runs}, key=_order)
    if args.baseline is None:  # runs without plain training (a pse-only sweep) get no differences
        args.baseline = default_baseline(variants)
    elif args.baseline not in variants:
        raise UsageError(
            f"--baseline {args.baseline} is not a variant of these runs "
            f"({', '.join(variants)}): every difference would be empty"
        )
    out = Path(args.out)
    try:
        table = write_report(runs, out, args.baseline, metrics=metrics)
    except ValueError as e:
        raise UsageError(str(e)) from None
    print(table)
    written = [out / "cells.csv", out / "table.md", out / "levels.png", out / "curves.png"]
    if args.eval:
        evaluated = eval_table(runs, args.eval, args.baseline)
        if evaluated is None:
            raise UsageError(
                f"no run folder has eval/{args.eval}.json (python -m pse_jax.evaluate writes it)"
            )
        (out / "eval.md").write_text(evaluated)
        print(evaluated)
        written.append(out / "eval.md")
    print(f"{len(runs)} runs | " + " | ".join(map(str, written)))


def main(argv=None) -> int:
    return run_command(lambda: _main(argv))


if __name__ == "__main__":
    sys.exit(main())
