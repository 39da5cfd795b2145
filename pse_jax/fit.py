"""Training a compiled group: the cells of one static config (``cells x seeds`` runs on one
``vmap`` axis) trained chunk by chunk, logged, checkpointed and resumable. ``python -m
pse_jax.train`` trains one cell through ``fit``; ``python -m pse_jax.sweep`` a grid of them."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any

from pse_jax import compile_cache
from pse_jax.chunks import chunk_program, first_fault, vmap_block
from pse_jax.distributed import (
    agree,
    barrier,
    check_runs_split,
    gather,
    is_multiprocess,
    is_primary,
    on_primary,
)
from pse_jax.errors import TrainingFault, UsageError
from pse_jax.experiment import Experiment
from pse_jax.interrupt import GracefulStop, in_background
from pse_jax.memory import check_memory, planned_bytes, replay_history, replay_memory, tree_bytes
from pse_jax.metrics_log import chunk_rows, open_loggers
from pse_jax.run_summary import write_summaries

RANDOM_BASELINE_SEED = (
    12345  # the random-policy yardstick in every summary: one fixed draw for all runs
)


@dataclasses.dataclass(frozen=True)
class Cell:
    """One configuration of a compiled group: its experiment and the run folder its
    ``config.yaml``, ``metrics.csv``, ``curves.png`` and ``summary.json`` go to."""

    exp: Experiment
    folder: Path


def group_updates(exp: Experiment) -> int:
    """Updates a run of ``exp`` does: its budget rounded up to whole chunks of ``log_every``."""
    return -(-exp.alg.num_updates // exp.run.log_every) * exp.run.log_every


def group_steps(cells: list[Cell]) -> int:
    """Env steps a compiled group does over all its cells and seeds (what a progress bar counts)."""
    exp = cells[0].exp
    return len(cells) * exp.run.seeds * group_updates(exp) * exp.alg.steps_per_update


def fit(
    cells: list[Cell], checkpoint_dir: Path, resuming: bool, out=sys.stdout, bar=None
) -> list[dict]:
    """``_fit`` holding the lock of every folder it writes (``RunFolder.lock``): a second process
    on the same run folder is refused (``RunFolderBusy``) before anything is written. A job of
    several processes: process 0 holds the locks, and every process is refused when it cannot
    take them."""
    from pse_jax.runs import RunFolder

    paths = {str(p): p for p in [checkpoint_dir, *(c.folder for c in cells)]}
    locks = []
    try:
        for p in paths.values():
            lock = on_primary(RunFolder(p).lock)
            if is_primary():
                locks.append(lock)
        return _fit(cells, checkpoint_dir, resuming, out, bar)
    finally:
        for handle in locks:
            handle.close()


def _fit(
    cells: list[Cell], checkpoint_dir: Path, resuming: bool, out=sys.stdout, bar=None
) -> list[dict]:
    """Train every cell of a group for every seed in one compiled call per chunk; ``-> summaries``.

    The cells share all static config (algorithm, network, group, budget, seeds) and differ only
    in their env params, so ``cells x seeds`` runs are one flat ``vmap`` axis over
    ``(key, env params)`` pairs: seed ``i`` of every cell uses the same key as seed ``i`` of a
    ``train`` run, so a cell equals the run ``train`` makes of its config. The state is
    checkpointed in ``checkpoint_dir/checkpoints``; each cell's rows go to its own folder.
    ``bar``: a tqdm bar counting env steps (one of its own when ``None``).
    """
    group = _group(cells, checkpoint_dir, out)
    buffer_bytes = _plan_state_memory(group, out)
    start = _resume(group, resuming, out)
    if start.finished is not None:
        return start.finished
    _write_configs(group, fresh=start.state is None)
    print("compiling (first call) ...", file=out, flush=True)
    ticker = _compile_ticker(group)
    cached = group.exp.run.compile_cache
    with compile_cache.loading() if cached else contextlib.nullcontext(lambda: 0) as served:
        state, compiled, compile_time, random_metrics = _compile_and_init(
            group, start.state, ticker
        )
    if ticker is not None:
        print(file=sys.stderr)  # end the counter's line
    loaded = served()
    print(
        f"compiled in {compile_time:.1f} s"
        + (
            f" ({loaded} program{'s' * (loaded != 1)} loaded from the compilation cache in "
            f"{compile_cache.folder()}; compile_cache=false compiles afresh)"
            if loaded
            else ""
        ),
        file=out,
        flush=True,
    )
    totals = _Totals.carried(start.timing, compile_time)
    loads = _train_chunks(group, compiled, state, start.manager, totals, bar)
    summaries = (
        write_summaries(group, random_metrics, totals, loads, buffer_bytes) if is_primary() else []
    )
    barrier("pse_jax: summaries written")
    return summaries or [f.read_summary() for f in group.folders]


@dataclasses.dataclass(frozen=True)
class _Group:
    """A compiled group's fixed parts: its cells, their run folders, the folder of its
    checkpoints, the flat run axis (``cells x seeds``) and the jitted init and chunk."""

    cells: list[Cell]
    folders: list  # a RunFolder per cell
    store: Any  # the RunFolder holding checkpoints/
    keys: Any  # a PRNG key per run: seed i of every cell has the key of seed i
    params: Any  # env params per run: run i is cell i // seeds, seed i % seeds
    shard: bool  # the run axis is split over the devices
    init: Any  # jitted (keys, params) -> learner states
    abstract: Any  # the learner states' shapes and dtypes
    step_chunk: Any  # jitted states -> (states, metrics), its input donated

    @property
    def exp(self) -> Experiment:
        return self.cells[0].exp

    @property
    def seeds(self) -> int:
        return self.exp.run.seeds

    @property
    def runs(self) -> int:
        return len(self.cells) * self.seeds

    @property
    def total_updates(self) -> int:
        return group_updates(self.exp)

    @property
    def steps_per_chunk(self) -> int:
        return self.runs * self.exp.run.log_every * self.exp.alg.steps_per_update

    @property
    def metric_names(self) -> list[str]:
        """The metrics of the progress bar, the curves and the summary."""
        env = self.exp.env
        if env.task_metric:
            return ["episode_return", env.task_metric, "episode_length"]
        return ["episode_return"]


def _group(cells: list[Cell], checkpoint_dir: Path, out) -> _Group:
    """The group's run axis and its jitted init and chunk (nothing compiled yet); says how the
    runs are placed when there are several devices."""
    import jax
    import jax.numpy as jnp

    from envs.core import stack_params
    from pse_jax.runs import RunFolder
    from pse_jax.sharding import can_shard, seed_sharding, shard_seeds

    exp = cells[0].exp
    env, alg_cfg = exp.env, exp.alg
    if exp.run.compile_cache:
        compile_cache.enable()
    num_cells, seeds, chunk = len(cells), exp.run.seeds, exp.run.log_every
    runs = num_cells * seeds

    learner = exp.learner()  # its update steps the envs with the params kept in the state
    seed_keys = jax.random.split(jax.random.PRNGKey(exp.run.seed), seeds)
    keys = jnp.tile(seed_keys, (num_cells, 1))
    per_cell = stack_params(
        [c.exp.env_params for c in cells]
    )  # run i: cell i // seeds, seed i % seeds
    params = jax.tree_util.tree_map(lambda x: jnp.repeat(x, seeds, axis=0), per_cell)
    if is_multiprocess():  # every process feeds its block of the run axis
        check_runs_split(
            runs, jax.device_count(), jax.process_count(), f"training {checkpoint_dir}"
        )
    shard = jax.device_count() > 1 and can_shard(runs)
    what = (
        f"{seeds} seeds" if num_cells == 1 else f"{runs} runs ({num_cells} cells x {seeds} seeds)"
    )
    if shard:  # JAX's SPMD over the run axis: the same jitted program, partitioned by its inputs
        keys, params = shard_seeds(keys), shard_seeds(params)
        processes = f" of {jax.process_count()} processes" if is_multiprocess() else ""
        print(f"{what} sharded over {jax.device_count()} devices{processes}", file=out, flush=True)
    elif jax.device_count() > 1:
        print(
            f"{what} do not split over {jax.device_count()} devices: running on one "
            f"(use a multiple of {jax.device_count()} to shard)",
            file=out,
            flush=True,
        )
    placed = (
        dict(out_shardings=seed_sharding()) if shard else {}
    )  # every state leaf split over devices
    init = jax.jit(
        jax.vmap(lambda k, p: exp.module.make_learner(alg_cfg, env, p).init(k)), **placed
    )
    abstract = jax.eval_shape(init, keys, params)

    # sharded: every leaf of the state and the metrics carries the run axis; pinning both sides
    # keeps the outputs placed as the inputs were, so the compiled chunk accepts its own output
    placement = dict(in_shardings=seed_sharding(), out_shardings=seed_sharding()) if shard else {}
    block = vmap_block(exp.run.vmap_runs, learner, runs, shard)
    # the state is donated: a chunk updates it in place (the replay buffers would
    # be copied otherwise)
    step_chunk = jax.jit(chunk_program(learner, chunk, runs, block), donate_argnums=0, **placement)
    return _Group(
        cells=cells,
        folders=[RunFolder(c.folder) for c in cells],
        store=RunFolder(checkpoint_dir),
        keys=keys,
        params=params,
        shard=shard,
        init=init,
        abstract=abstract,
        step_chunk=step_chunk,
    )


def _plan_state_memory(group: _Group, out) -> int | None:
    """Refuse learner states (replay buffers included) that cannot fit in memory, before
    anything is compiled; ``-> replay buffer bytes per run`` (``None`` without one)."""
    exp = group.exp
    buffer_bytes = replay_memory(group.abstract, group.runs, out, replay_history(exp.alg, exp.env))
    check_memory(
        "the learner states", tree_bytes(group.abstract), group.runs
    )  # once: a chunk updates them in place
    return buffer_bytes


def _check_compiled_memory(what: str, compiled, runs: int) -> None:
    """Refuse a compiled call whose XLA memory plan does not fit (``check_memory``)."""
    check_memory(what, planned_bytes(compiled), runs)


@dataclasses.dataclass
class _Start:
    """Where training starts: the checkpoint manager, the restored state (``None``: from update
    0), the timing totals carried over, and the summaries of a finished run (nothing to train)."""

    manager: Any
    state: Any = None
    timing: dict = dataclasses.field(default_factory=dict)
    finished: list[dict] | None = None


def _resume(group: _Group, resuming: bool, out) -> _Start:
    """Restore the latest checkpoint of a resumed run and cut its CSVs back to it; refuses
    (``UsageError``) a folder with rows but no checkpoints, or a budget below what was done."""
    from pse_jax.runs import SUMMARY_FILE

    store, folders = group.store, group.folders
    if (
        resuming
        and not (store.path / "checkpoints").is_dir()
        and any(f.read_metrics() for f in folders)
    ):
        raise UsageError(
            f"cannot resume {store.path}: its metrics.csv has rows but its checkpoints/ folder is "
            "missing: start a new run with another out="
        )
    manager = store.checkpoint_manager()  # creates checkpoints/ (empty until the first save)
    if not resuming:
        return _Start(manager)
    _check_trained_config(group, store.checkpoint_config(manager))
    done_step, state, saved = store.restore_checkpoint(
        manager,
        _placed(group.abstract, group.shard),
        warn=lambda m: print(f"warning: {m}", file=sys.stderr, flush=True),
        drop_unreadable=True,
    )
    if state is not None and done_step > group.total_updates:
        raise UsageError(
            f"cannot resume {store.path} with total_steps={group.exp.run.total_steps}: it has done "
            f"{done_step} updates ({done_step * group.exp.alg.steps_per_update:,} env steps per "
            "seed) already"
        )
    if (
        state is not None
        and done_step == group.total_updates
        and all((f.path / SUMMARY_FILE).exists() for f in folders)
    ):
        print(
            f"{store.path} is finished (update {done_step}): nothing left to train",
            file=out,
            flush=True,
        )
        return _Start(manager, finished=[_here(f.read_summary(), f, store) for f in folders])
    timing = (saved or {}).get("timing", {})
    if state is not None and is_primary():
        for folder in folders:
            _say_lost_rows(folder, folder.truncate_metrics(done_step), done_step)
        print(f"resuming from update {done_step}", file=out, flush=True)
    return _Start(manager, state, timing)


def _here(summary: dict, folder, store) -> dict:
    """A stored summary with its paths where the run folder is now (it may have been moved since,
    or be resumed from another directory)."""
    from pse_jax.runs import CURVES_FILE

    return {
        **summary,
        "run_dir": str(folder.path),
        "checkpoint": str(store.path / "checkpoints"),
        "curves": str(folder.path / CURVES_FILE),
    }


def _placed(abstract, shard: bool):
    """``abstract`` with the placement a restored state takes: split over the devices (of every
    process), or on the first device. Orbax restores a checkpoint saved by any number of devices
    or processes into it."""
    import jax

    from pse_jax.sharding import seed_sharding

    sharding = seed_sharding() if shard else jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree_util.tree_map(
        lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding), abstract
    )


def _say_lost_rows(folder, torn: int, done_step: int) -> None:
    """Warn about a torn last row dropped from ``metrics.csv`` and about updates with no row."""
    warn = lambda m: print(f"warning: {m}", file=sys.stderr, flush=True)  # noqa: E731
    if torn:
        warn(f"{folder.metrics_path}: dropped {torn} torn row(s) (written when the run stopped)")
    missing = folder.missing_updates(done_step)
    if missing:
        seed, updates = next(iter(missing.items()))
        warn(
            f"{folder.metrics_path} has no row for {len(updates)} update(s) up to {done_step} of "
            f"seed {seed} (first {updates[0]}; {len(missing)} seed(s) in all), cut by hand or "
            "lost: the curves and the summary skip them"
        )


def _check_trained_config(group: _Group, saved: dict | None) -> None:
    """Refuse (``UsageError``) to resume when the config the run resumes with differs from the
    one its checkpoint was trained with (a hand-edited ``config.yaml``), outside the fields a
    resume may change; options a checkpoint predates are not compared."""
    from pse_jax.experiment import RESUMABLE, flatten

    if not saved:
        return
    current = _checkpoint_config(group.cells)
    if "configs" in current:
        pairs = list(zip(saved.get("configs", []), current["configs"]))
    else:
        pairs = [(saved, current)]
    free = set(RESUMABLE) | {"out", "resume", "timing"}
    for trained, now in pairs:
        trained, now = flatten(trained), flatten(now)
        for key in sorted(set(trained) & set(now)):
            if key not in free and trained[key] != now[key]:
                raise UsageError(
                    f"cannot resume {group.store.path}: its config.yaml says {key}={now[key]!r} "
                    f"but its checkpoint was trained with {key}={trained[key]!r}; put it back "
                    f"(a resume may change only {', '.join(RESUMABLE)})"
                )


def _write_configs(group: _Group, fresh: bool) -> None:
    """Save each cell's config as trained from here on (``total_steps`` may have grown); a run
    starting from update 0 (``fresh``) drops the rows of any earlier try."""
    from omegaconf import OmegaConf

    from pse_jax.runs import CONFIG_FILE

    if not is_primary():
        return
    for cell, folder in zip(group.cells, group.folders):
        OmegaConf.save(OmegaConf.create(cell.exp.conf), folder.path / CONFIG_FILE)
    if fresh:  # initialised below, while the chunk compiles
        for folder in group.folders:
            if folder.metrics_path.exists():
                folder.metrics_path.unlink()


def _compile_ticker(group: _Group):
    """On a terminal with progress shown, the seconds spent compiling, counted on one line."""
    if not (group.exp.run.progress and sys.stderr.isatty() and is_primary()):
        return None

    def tick(seconds):
        print(f"\rcompiling (first call) ... {seconds:.0f} s", end="", file=sys.stderr, flush=True)

    return tick


def _compile_and_init(group: _Group, state, tick=None):
    """Compile the chunk in a background thread while the state is initialised (unless
    restored) and the random-policy yardstick measured: XLA compiles with the GIL released;
    ``tick(seconds)`` is called about once a second meanwhile (``_compile_ticker``).
    ``-> (state, compiled chunk, compile seconds, random-policy metrics per cell)``."""

    def compile_chunk():
        t0 = time.time()
        return group.step_chunk.lower(group.abstract).compile(), time.time() - t0

    compiling = in_background(compile_chunk)
    if state is None:
        init_compiled = group.init.lower(group.keys, group.params).compile()
        try:
            _check_compiled_memory("initialising the learners", init_compiled, group.runs)
        except UsageError:
            compiling()  # an XLA compile must not be running when the interpreter exits
            raise
        state = init_compiled(group.keys, group.params)
    random_metrics = _random_policy(group)
    compiled, compile_time = compiling(tick=tick)
    _check_compiled_memory("a compiled chunk's buffers", compiled, group.runs)
    return state, compiled, compile_time, random_metrics


def _random_policy(group: _Group) -> list[dict]:
    """The random-policy metrics of each cell's env (one fixed draw: ``RANDOM_BASELINE_SEED``)."""
    import jax

    from envs.rollout import random_policy_metrics

    env = group.exp.env
    random_fn = jax.jit(
        lambda p: random_policy_metrics(env, p, jax.random.PRNGKey(RANDOM_BASELINE_SEED))
    )
    return [{k: float(v) for k, v in random_fn(c.exp.env_params).items()} for c in group.cells]


@dataclasses.dataclass
class ChunkLoads:
    """Per chunk of this segment: the 1-minute load average after it, its seconds and the CPU
    seconds this process (every thread) spent in it. A chunk that got a small part of the CPU
    the run's own busiest chunks got was starved by other work, which the load average does not
    show when this process runs at a lower priority (``nice``)."""

    load: list = dataclasses.field(default_factory=list)
    seconds: list = dataclasses.field(default_factory=list)
    cpu_seconds: list = dataclasses.field(default_factory=list)

    def add(self, seconds: float, cpu_seconds: float) -> None:
        self.load.append(os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan"))
        self.seconds.append(seconds)
        self.cpu_seconds.append(cpu_seconds)

    def __bool__(self) -> bool:
        return bool(self.seconds)


@dataclasses.dataclass
class _Totals:
    """Timing totals over every segment (process) of a run, kept in each checkpoint."""

    train_time: float
    compile_time: float
    steps_done: int
    segments: int

    @classmethod
    def carried(cls, timing: dict, compile_time: float) -> _Totals:
        """The totals a checkpoint carried (``timing``; none: a new run) plus this segment's."""
        return cls(
            train_time=timing.get("train_time_s", 0.0),
            compile_time=compile_time + timing.get("compile_time_s", 0.0),
            steps_done=timing.get("env_steps", 0),
            segments=timing.get("segments", 0) + 1,
        )

    def as_json(self) -> dict:
        return {
            "train_time_s": self.train_time,
            "compile_time_s": self.compile_time,
            "env_steps": self.steps_done,
            "segments": self.segments,
        }


class _Checkpoints:
    """Saves the group's state with the totals: every ``checkpoint_every`` seconds, at the end,
    and on Ctrl-C unless the last finished chunk is saved already."""

    def __init__(self, group: _Group, manager, totals: _Totals, saved: int):
        self.group, self.manager, self.totals = group, manager, totals
        self.saved, self.last_save = saved, time.time()

    def save(self, done: int, state) -> None:
        config = {**_checkpoint_config(self.group.cells), "timing": self.totals.as_json()}
        self.group.store.save_checkpoint(self.manager, done, state, config)
        self.saved, self.last_save = done, time.time()

    def due(self, done: int) -> bool:
        """At the end of training, or ``checkpoint_every`` seconds after the last save."""
        every = self.group.exp.run.checkpoint_every
        return done >= self.group.total_updates or time.time() - self.last_save >= every

    def on_interrupt(self, done: int, state) -> None:
        """Keep the last finished chunk (the CSVs already hold it)."""
        if done != self.saved:
            self.save(done, state)


def _progress_bar(group: _Group, bar, start_update: int):
    """``bar``, or one of its own (``-> (bar, own)``), advanced past what a resumed run did."""
    from tqdm import tqdm

    own_bar = bar is None
    if own_bar:
        bar = tqdm(
            total=group_steps(group.cells),
            unit="step",
            unit_scale=True,
            disable=not group.exp.run.progress or not is_primary(),
            file=sys.stderr,
            dynamic_ncols=True,
        )
    bar.update(start_update * group.runs * group.exp.alg.steps_per_update)
    return bar, own_bar


def _train_chunks(group: _Group, compiled, state, manager, totals: _Totals, bar) -> list[float]:
    """Run compiled chunks until the budget is done: log each chunk's rows, stop at a NaN or inf
    (``TrainingFault``), checkpoint at the cadence, show progress. The first Ctrl-C stops after
    the running chunk and saves it; a second one during a chunk keeps the last checkpoint.
    ``-> ChunkLoads``: the 1-minute load average after each chunk, and each chunk's seconds and
    the CPU seconds this process spent in it (was the machine otherwise idle?)."""
    import jax

    start_update = updates_done(state)
    bar, own_bar = _progress_bar(group, bar, start_update)
    checkpoints = _Checkpoints(group, manager, totals, saved=start_update)
    loads = ChunkLoads()
    stop = GracefulStop()
    loggers = [open_loggers(group.exp.run.logger, f) if is_primary() else [] for f in group.folders]
    several = is_multiprocess()
    stop_agreed = False  # several processes stop together, after the same chunk
    try:
        while updates_done(state) < group.total_updates:
            if stop_agreed or (stop.requested and not several):
                stop_agreed = True
                raise stop.exception()
            t, cpu = time.time(), time.process_time()
            new_state, metrics = compiled(state)
            state = None  # donated to the chunk: only its output is valid
            metrics = gather(metrics)
            jax.block_until_ready(new_state)
            elapsed = time.time() - t
            loads.add(elapsed, time.process_time() - cpu)
            latest = _log_chunk(group, loggers, metrics, totals.train_time, elapsed)
            _check_fault(group, metrics, checkpoints.saved)
            state = new_state
            totals.train_time += elapsed
            totals.steps_done += group.steps_per_chunk
            done = updates_done(state)
            save, stop_agreed = agree(checkpoints.due(done), stop.requested)
            if save:
                checkpoints.save(done, state)
            _show_progress(bar, latest, group.metric_names, group.steps_per_chunk)
    except KeyboardInterrupt:  # keep the last finished chunk (the CSVs already hold it)
        # (Ctrl-C or SIGTERM; None: a second one during a chunk, the last checkpoint stays;
        # several processes save only when they stop together: Orbax's save is collective)
        if state is not None and (stop_agreed or not several):
            checkpoints.on_interrupt(updates_done(state), state)
        raise
    finally:
        stop.restore()
        if own_bar:
            bar.close()
        for logs in loggers:
            for log in logs:
                log.close()
    return loads


def updates_done(state) -> int:
    """The updates a (possibly split, possibly multi-process) learner state has done: every run
    of a group is at the same update, so this process's first block says it."""
    import numpy as np

    return int(np.asarray(state.update.addressable_shards[0].data).reshape(-1)[0])


def _log_chunk(group: _Group, loggers, metrics: dict, trained_s: float, chunk_s: float) -> list:
    """Write each cell's rows of a chunk to its loggers; ``-> the rows of its last update``."""
    import jax

    seeds, latest = group.seeds, []
    for c, logs in enumerate(loggers):
        rows = chunk_rows(
            jax.tree_util.tree_map(lambda x: x[c * seeds : (c + 1) * seeds], metrics),
            seeds,
            group.exp.run.log_every,
            trained_s,
            chunk_s,
        )
        for log in logs:
            log.write(rows)
        latest += rows[-seeds:]
    return latest


def _check_fault(group: _Group, metrics: dict, saved: int) -> None:
    """``TrainingFault`` at a chunk's first NaN or inf: the diverged state is not saved, the last
    checkpoint is the last good one."""
    fault = first_fault(metrics, group.exp.env.metric_names)
    if fault is not None:
        raise TrainingFault(
            _fault_message(fault, saved, group.cells, group.seeds, metrics, group.store.path)
        )


def _show_progress(bar, latest: list[dict], metric_names: list[str], steps: int) -> None:
    """Advance the bar by a chunk's env steps, showing its last update's mean metrics."""
    import numpy as np

    with warnings.catch_warnings():  # no episode finished yet in this chunk
        warnings.simplefilter("ignore", RuntimeWarning)
        shown = {k: np.nanmean([r[k] for r in latest]) for k in metric_names}
    bar.set_postfix({k.replace("episode_", ""): f"{v:.3f}" for k, v in shown.items()})
    bar.update(steps)


def _fault_message(
    fault, good: int, cells: list[Cell], seeds: int, metrics: dict, store: Path
) -> str:
    import numpy as np

    u, r, name, value = fault
    update = int(np.asarray(metrics["update"])[r, u])
    where = f"seed {r % seeds}" + (
        f" of cell {cells[r // seeds].folder.name}" if len(cells) > 1 else ""
    )
    what = "became NaN or inf" if name == "a parameter" else f"is {value}"
    kept = (
        f"the last good checkpoint is update {good} in {store / 'checkpoints'}"
        if good
        else "no checkpoint kept (it diverged before the first one)"
    )
    return (
        f"training diverged at update {update} ({where}): {name} {what}; {kept}; metrics.csv holds "
        "the chunk that diverged (lower alg.lr, check alg.gamma)"
    )


def _checkpoint_config(cells: list[Cell]) -> dict:
    if len(cells) == 1:
        return cells[0].exp.conf
    return {"cells": [str(c.folder) for c in cells], "configs": [c.exp.conf for c in cells]}
