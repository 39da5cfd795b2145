"""``python -m pse_jax.sweep env=wildlife env.noise=0,3,6,9 pse=none,da,pse seeds=8``: a grid of
configs, its seeds and noise levels trained as few compiled calls as the grid allows.

Any override may list several values with Hydra's sweep syntax (``a,b,c``, ``range(0,10,3)``);
the sweep is their Cartesian product, one *cell* per combination. Cells that differ only in env
params (the env's ``param_fields``: noise level, noise mean, terrain map) form one *group*: one
compiled program, ``cells x seeds`` runs as one ``vmap`` axis over ``(key, env params)``
(``pse_jax.fit.fit``), sharded over devices when there are several. Cells that change static
config (PSE mode, group, network, budget) are compiled once per group. Seed ``i`` of a cell uses
the key ``python -m pse_jax.train`` gives seed ``i``, so a cell is the run ``train`` makes of it.

Layout of the sweep folder::

    sweep.yaml       the command line, what is swept, every cell and its group
    cells/<cell>/    a run folder per cell (config.yaml, metrics.csv, summary.json, curves.png)
    groups/<g>/      the Orbax checkpoints of each compiled group
    metrics.csv      every cell's metrics, one column per swept field (tidy)
    cells.csv        per cell and seed: final return, task metric, env steps to threshold
    table.md         per cell mean [95 % CI], n, env steps to threshold, difference to pse=none
    sweep.png        final return against the swept level, one line per variant, 95 % bands
    curves.png       learning curves, one panel per level

Ctrl-C stops after the chunk running and keeps it; ``resume=<sweep folder>`` goes on from every
group's last checkpoint (finished groups are not retrained). Bad input exits with status 2 and
one line on stderr, before anything is written.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from pse_jax.cli import run_command
from pse_jax.distributed import check_job_split, is_primary, launch, on_primary
from pse_jax.experiment import UsageError, build, compose, flatten, make_env
from pse_jax.fit import Cell, fit, group_steps, group_updates
from pse_jax.options_help import help_text
from pse_jax.runs import check_new_folder

SWEEP_FILE = "sweep.yaml"
NOT_SWEPT = (
    "out",
    "resume",
    "progress",
    "checkpoint_every",
    "compile_cache",
)  # options of the sweep itself
RESUMABLE = ("progress", "checkpoint_every")  # what may change when a sweep is resumed


def group_folder(root: Path, group: int) -> Path:
    """Where compiled group ``group`` (its index in ``sweep.yaml``) of the sweep in ``root`` keeps
    its checkpoints."""
    return root / "groups" / f"g{group}"


@dataclass(frozen=True)
class Plan:
    """A sweep expanded: its cells in order, what each sets, and the compiled groups."""

    argv: list  # the command line (without resume=)
    swept: dict  # key -> values as written
    names: list  # cell folder names
    values: list  # per cell, {swept key: resolved value}
    cells: list  # pse_jax.fit.Cell per cell
    groups: list  # cell indices per compiled group
    level_key: str  # the swept field drawn on the x axis

    def at(self, root: Path) -> Plan:
        """The plan with its cell folders under the sweep folder ``root``."""
        cells = [Cell(c.exp, root / "cells" / n) for c, n in zip(self.cells, self.names)]
        return dataclasses.replace(self, cells=cells)


def parse(argv: list[str]) -> tuple[list[str], dict[str, list[str]]]:
    """``(fixed overrides, {swept key: [value, ...]})`` of a command line."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        overrides = OverridesParser.create().parse_overrides(list(argv))
    except HydraException as e:
        raise UsageError(str(e).strip().splitlines()[0]) from None
    fixed, swept = [], {}
    for arg, o in zip(argv, overrides):
        key = o.key_or_group
        if not o.is_sweep_override():
            fixed.append(arg)
            continue
        if key in NOT_SWEPT:
            raise UsageError(
                f"{key} is an option of the sweep itself and cannot take several values"
            )
        if key in swept:
            raise UsageError(f"{key} is swept twice")
        values = list(o.sweep_string_iterator())
        if not values:
            raise UsageError(f"{key} lists no value ({o.input_line or key}): give at least one")
        if len(set(values)) != len(values):
            raise UsageError(f"{key} lists a value twice: {','.join(values)}")
        swept[key] = values
    return fixed, swept


def cell_name(values: dict[str, str]) -> str:
    """A folder name from a cell's swept values: ``env.noise=3+pse=da`` (``single`` for none)."""
    if not values:
        return "single"
    return "+".join(re.sub(r"[^A-Za-z0-9._=-]", "_", f"{k}={v}") for k, v in values.items())


def static_key(conf: dict, env) -> str:
    """What must be equal for two cells to share a compiled program: the config without the
    env's param fields (and without options that do not change what is trained)."""
    drop = {f"env.{f}" for f in env.param_fields} | set(NOT_SWEPT)
    return repr(sorted((k, v) for k, v in flatten(conf).items() if k not in drop))


def make_plan(argv: list[str]) -> Plan:
    """Every cell composed and built (bad input is a UsageError here, before any
    file is written)."""
    import itertools

    import jax

    fixed, swept = parse(argv)
    keys = list(swept)
    names, values, cells, by_key = [], [], [], {}
    for combo in itertools.product(*(swept[k] for k in keys)):
        chosen = dict(zip(keys, combo))
        try:
            exp = build(compose(fixed + [f"{k}={v}" for k, v in chosen.items()]))
        except UsageError as e:
            where = f" (cell {cell_name(chosen)})" if chosen else ""
            raise UsageError(f"{e}{where}") from None
        name = cell_name(chosen)
        flat = flatten(exp.conf)
        resolved = {k: flat.get(k, chosen[k]) for k in keys}
        if resolved in values:
            twin = names[values.index(resolved)]
            raise UsageError(
                f"cells {twin} and {name} are the same config (their values resolve alike): "
                "list each value once"
            )
        names.append(name)
        values.append(resolved)
        cells.append(Cell(exp, Path("cells") / name))
        by_key.setdefault(static_key(exp.conf, exp.env), []).append(len(cells) - 1)
    groups = list(by_key.values())
    for members in groups:  # the env must really be the same program: only its params differ
        first = cells[members[0]].exp
        shape = (
            jax.tree_util.tree_structure(first.env_params),
            [x.shape for x in jax.tree_util.tree_leaves(first.env_params)],
        )
        for i in members[1:]:
            exp = cells[i].exp
            same_params = {
                f: first.conf["env"][f] for f in exp.env.param_fields if f in first.conf["env"]
            }
            env_as_first, _ = make_env({**exp.conf["env"], **same_params})
            other = (
                jax.tree_util.tree_structure(exp.env_params),
                [x.shape for x in jax.tree_util.tree_leaves(exp.env_params)],
            )
            if env_as_first != first.env or other != shape:
                raise UsageError(
                    f"cells {names[members[0]]} and {names[i]} differ in more than env params "
                    f"({', '.join(exp.env.param_fields)}): a bug in env "
                    f"{exp.conf['env']['name']}'s param_fields"
                )
    return Plan(
        argv=list(argv),
        swept=swept,
        names=names,
        values=values,
        cells=cells,
        groups=groups,
        level_key=level_key(swept, values, cells),
    )


def level_key(swept: dict, values: list[dict], cells: list[Cell]) -> str:
    """The x axis of ``sweep.png``: the first swept env param with numeric values, else the first
    swept numeric field, else ``env.noise``."""

    def numeric(k):
        return all(isinstance(v[k], (int, float)) and not isinstance(v[k], bool) for v in values)

    params = {f"env.{f}" for c in cells for f in c.exp.env.param_fields}
    for k in swept:
        if k in params and numeric(k):
            return k
    return next((k for k in swept if numeric(k)), "env.noise")


def default_sweep_dir(plan: Plan) -> Path:
    envs = sorted({c.exp.conf["env"]["name"] for c in plan.cells})
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("sweeps") / f"{envs[0] if len(envs) == 1 else 'mixed'}-{stamp}"


def group_runs(plan: Plan) -> list[int]:
    """The runs (cells x seeds) of each compiled group."""
    return [len(members) * plan.cells[members[0]].exp.run.seeds for members in plan.groups]


def describe(plan: Plan) -> str:
    seeds = plan.cells[0].exp.run.seeds
    grid = " x ".join(f"{k} {','.join(v)}" for k, v in plan.swept.items()) or "one config"
    return (
        f"{len(plan.cells)} cells ({grid}) x {seeds} seeds in {len(plan.groups)} compiled "
        f"group{'s' if len(plan.groups) > 1 else ''}"
    )


def group_label(plan: Plan, members: list[int]) -> str:
    """What a group's cells share among the swept fields (``pse=da``), for the progress line."""
    shared = [k for k in plan.swept if len({repr(plan.values[i][k]) for i in members}) == 1]
    return ", ".join(f"{k}={plan.values[members[0]][k]}" for k in shared) or "all cells"


# ----------------------------------------------------------------------------------------------
# Running
# ----------------------------------------------------------------------------------------------


def run(plan: Plan, root: Path, resuming: bool, out=sys.stdout) -> None:
    """Train every group of ``plan`` not yet done into ``root`` (locked meanwhile), then report."""
    from pse_jax.runs import RunFolder

    lock = on_primary(RunFolder(root).lock)  # held while this job trains the sweep
    try:
        _run(plan, root, resuming, out)
    finally:
        if is_primary():
            lock.close()


def _run(plan: Plan, root: Path, resuming: bool, out) -> None:
    import yaml
    from tqdm import tqdm

    record = {
        "command": "python -m pse_jax.sweep " + " ".join(plan.argv),
        "argv": plan.argv,
        "swept": plan.swept,
        "level_key": plan.level_key,
        "cells": [
            {"name": n, "group": g, "values": plan.values[i]}
            for g, members in enumerate(plan.groups)
            for i in members
            for n in [plan.names[i]]
        ],
    }
    if is_primary():
        (root / SWEEP_FILE).write_text(yaml.safe_dump(record, sort_keys=False))
    print(f"pse_jax sweep: {describe(plan)} | sweep folder {root}", file=out, flush=True)
    done = [
        all((plan.cells[i].folder / "summary.json").exists() for i in members)
        for members in plan.groups
    ]
    total = sum(group_steps([plan.cells[i] for i in members]) for members in plan.groups)
    initial = sum(group_steps([plan.cells[i] for i in m]) for m, d in zip(plan.groups, done) if d)
    progress = plan.cells[0].exp.run.progress
    bar = tqdm(
        total=total,
        initial=initial,
        unit="step",
        unit_scale=True,
        disable=not progress or not is_primary(),
        file=sys.stderr,
        dynamic_ncols=True,
    )
    try:
        for g, members in enumerate(plan.groups):
            if done[g]:
                print(
                    f"group {g + 1}/{len(plan.groups)} ({group_label(plan, members)}): done",
                    file=out,
                    flush=True,
                )
                continue
            cells = [plan.cells[i] for i in members]
            exp = cells[0].exp
            updates = group_updates(exp)
            print(
                f"group {g + 1}/{len(plan.groups)} ({group_label(plan, members)}): {len(cells)} "
                f"cells x {exp.run.seeds} seeds = {len(cells) * exp.run.seeds} runs in one "
                f"compiled call, {updates} updates x {exp.alg.steps_per_update} env steps per run"
                + (
                    f" ({updates * exp.alg.steps_per_update:,} env steps: total_steps="
                    f"{exp.run.total_steps:,} rounded up to whole updates and chunks)"
                    if updates * exp.alg.steps_per_update != exp.run.total_steps
                    else ""
                ),
                file=out,
                flush=True,
            )
            bar.set_description(f"group {g + 1}/{len(plan.groups)}")
            fit(cells, group_folder(root, g), resuming, out, bar)
    finally:
        bar.close()
    if not is_primary():
        return
    table = report(root)
    print("\n" + table, file=out)
    print(
        f"sweep folder {root}: table.md, sweep.png, curves.png, metrics.csv, cells.csv",
        file=out,
        flush=True,
    )


def report(root: Path) -> str:
    """Write the sweep's tidy ``metrics.csv`` and its ``cells.csv``, ``table.md``, ``sweep.png``
    and ``curves.png`` from its cell folders; returns the table."""
    import yaml

    from pse_jax.runs import RunFolder
    from pse_jax.stats import default_baseline, disambiguate, facets, run_record, write_report

    record = yaml.safe_load((root / SWEEP_FILE).read_text())
    level = record["level_key"]
    runs, extra = [], {}
    for cell in record["cells"]:
        path = root / "cells" / cell["name"]
        runs.append(run_record(path, yaml.safe_load((path / "config.yaml").read_text()), level))
        extra[cell["name"]] = cell["values"]
    for r, facet in zip(runs, facets([r["conf"] for r in runs], level)):
        r["facet"] = facet
    runs = disambiguate(runs)
    swept = list(record["swept"])
    with open(root / "metrics.csv", "w", newline="") as f:
        writer = None
        for cell in record["cells"]:
            for row in RunFolder(root / "cells" / cell["name"]).read_metrics():
                row = {"cell": cell["name"], **{k: cell["values"][k] for k in swept}, **row}
                if writer is None:
                    writer = csv.DictWriter(
                        f, fieldnames=list(row), extrasaction="ignore", restval=""
                    )
                    writer.writeheader()
                writer.writerow(row)
    baseline = default_baseline(
        r["variant"] for r in runs
    )  # pse=none of the sweep's network: none, none-mpn, ...
    return write_report(
        runs, root, baseline, level_name=level, extra_fields=extra, levels_file="sweep.png"
    )


# ----------------------------------------------------------------------------------------------
# Entry point
# ----------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    root = None

    def action():
        nonlocal root
        if "--help" in argv or "-h" in argv:
            fixed, _ = parse([a for a in argv if a not in ("--help", "-h")])
            print(help_text(__doc__, fixed, sweep=True))
            return
        args = launch(argv)  # the dist.* options out; a job of several processes joined
        out = sys.stdout if is_primary() else open(os.devnull, "w")
        resume = next((a.partition("=")[2] for a in args if a.startswith("resume=")), None)
        if resume:
            import yaml

            root = Path(resume)
            if not (root / SWEEP_FILE).exists():
                raise UsageError(
                    f"cannot resume {root}: no {SWEEP_FILE} there (is it a sweep folder?)"
                )
            changes = [a for a in args if not a.startswith("resume=")]
            wrong = [a for a in changes if a.partition("=")[0] not in RESUMABLE]
            if wrong:
                raise UsageError(
                    f"{wrong[0].partition('=')[0]} cannot change on resume (only "
                    f"{', '.join(RESUMABLE)} may)"
                )
            saved = yaml.safe_load((root / SWEEP_FILE).read_text())["argv"]
            changed = {a.partition("=")[0] for a in changes}
            plan = make_plan([a for a in saved if a.partition("=")[0] not in changed] + changes)
            check_job_split(group_runs(plan), f"resume={root}")
            run(plan.at(root), root, resuming=True, out=out)
        else:
            out_dir = next((a.partition("=")[2] for a in args if a.startswith("out=")), None)
            rest = [a for a in args if not a.startswith("out=")]
            plan = make_plan(rest)  # validated before the file system is touched
            check_job_split(group_runs(plan), "the sweep")

            def new_folder():  # one name for every process of a job: process 0's
                path = Path(out_dir) if out_dir else default_sweep_dir(plan)
                check_new_folder(path, "sweep")
                return path

            root = Path(on_primary(new_folder))
            run(plan.at(root), root, resuming=False, out=out)

    return run_command(action, lambda: f"python -m pse_jax.sweep resume={root}" if root else "")


if __name__ == "__main__":
    sys.exit(main())
