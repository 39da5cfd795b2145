"""``python -m pse_jax.train env=wildlife alg=mappo pse=pse seeds=4 ...``: train, log, checkpoint.

The host loop only logs, checkpoints and shows progress: each tick runs one compiled chunk of
``log_every`` updates for every seed at once (``jit(vmap(scan(update)))``). Bad input exits with
status 2 and one line on stderr. Ctrl-C saves the last finished chunk; ``resume=<run folder>``
continues from it and ends where an uninterrupted run would. A grid of configs (noise levels, modes)
is ``python -m pse_jax.sweep``, which trains through the same ``fit``.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Protocol

from pse_jax.cli import run_command
from pse_jax.errors import ConfigError, TrainingFault
from pse_jax.experiment import Experiment, UsageError, build, compose, resume_config

RANDOM_BASELINE_SEED = (
    12345  # the random-policy yardstick in every summary: one fixed draw for all runs
)


def default_run_dir(conf: dict) -> Path:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return (
        Path("runs") / f"{conf['env']['name']}-{conf['alg']['name']}-{conf['pse']['mode']}-{stamp}"
    )


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Cell:
    """One configuration of a compiled group: its experiment and the run folder its
    ``config.yaml``, ``metrics.csv``, ``curves.png`` and ``summary.json`` go to."""

    exp: Experiment
    folder: Path


def enable_compile_cache() -> None:
    import jax

    cache = os.environ.get("PSE_JAX_CACHE", os.path.expanduser("~/.cache/pse_jax/xla"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


# a gradient step reading at least this many network rows per run runs faster one run at a time
# on the CPU than vmapped over several (benchmarks/vmap_block.py)
SEQUENTIAL_ROWS = 8192


def vmap_block(vmap_runs: int | None, learner, runs: int, sharded: bool) -> int:
    """How many of a compiled call's ``runs`` advance together in one ``vmap``; the blocks run one
    after another. ``vmap_runs`` if set; else on the CPU 1 when a gradient step of one run is
    large (``learner.batch_rows >= SEQUENTIAL_ROWS``) and all of them when it is small, where a
    vmap keeps both cores busy; all of them on an accelerator. Sharded runs are one vmap, which
    XLA partitions over the devices (docs/design.md §14)."""
    import jax

    if sharded:
        return runs
    if vmap_runs is not None:
        return min(vmap_runs, runs)
    if jax.default_backend() == "cpu" and learner.batch_rows >= SEQUENTIAL_ROWS:
        return 1
    return runs


def chunk_program(learner, chunk: int, runs: int, block: int):
    """``states -> (states, metrics)``: ``chunk`` updates of every one of ``runs`` runs (the
    function ``fit`` compiles), ``block`` runs vmapped together and the blocks in sequence
    (``lax.map``). Every run has done the same number of updates, passed unbatched so that the
    learners' ``lax.cond`` s stay branches under the vmap over runs (``train/learner.py``)."""
    import jax

    def chunk_fn(state, start):
        def body(carry, _):
            s, step = carry
            s, metrics = learner.update(s, step)
            if learner.params is not None:
                metrics = {**metrics, PARAMS_FINITE: all_finite(learner.params(s))}
            return (s, step + 1), metrics

        (state, _), metrics = jax.lax.scan(body, (state, start), None, chunk)
        return state, metrics

    def all_runs(states):
        start = states.update[0]
        if block >= runs:
            return jax.vmap(chunk_fn, in_axes=(0, None))(states, start)
        return jax.lax.map(
            lambda s: chunk_fn(s, start), states, batch_size=None if block == 1 else block
        )

    return all_runs


PARAMS_FINITE = (
    "params_finite"  # a chunk's per-update flag (not logged): every trained parameter is finite
)
EPISODE_KEYS = (
    "episode_return",
    "episode_length",
    "episodes",
)  # nan in an update where no episode ended


def all_finite(tree):
    """One bool: every floating-point leaf of ``tree`` is finite (no NaN, no inf)."""
    import jax
    import jax.numpy as jnp

    leaves = [
        jnp.isfinite(x).all()
        for x in jax.tree_util.tree_leaves(tree)
        if jnp.issubdtype(x.dtype, jnp.floating)
    ]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def first_fault(metrics: dict, unchecked=()) -> tuple[int, int, str, float] | None:
    """The first ``(update index in the chunk, run, metric, value)`` at which a chunk's metrics
    ``{name: [runs, chunk]}`` hold a NaN or inf, in update order (``None`` if none). Episode
    metrics and ``unchecked`` (the env's own, nan when no episode ended) are not checked; nor,
    except for the parameters' flag, is an update that took no gradient step (``gradient_steps``
    0: the off-policy learners before ``learning_starts``, whose losses are nan by design)."""
    import numpy as np

    skip = set(EPISODE_KEYS) | set(unchecked) | {"update", "env_steps"}
    runs, chunk = np.asarray(metrics["update"]).shape
    learned = (
        np.asarray(metrics["gradient_steps"]) > 0
        if "gradient_steps" in metrics
        else np.ones((runs, chunk), bool)
    )
    names = [k for k in metrics if k not in skip]
    bad = np.stack(
        [
            ~np.asarray(metrics[k], bool)
            if k == PARAMS_FINITE
            else learned & ~np.isfinite(np.asarray(metrics[k], np.float64))
            for k in names
        ]
    )  # [K, runs, chunk]
    if not bad.any():
        return None
    k, r, u = min(
        zip(*np.nonzero(bad)), key=lambda i: (i[2], i[1], i[0])
    )  # update order, then run, then metric
    if names[k] == PARAMS_FINITE:
        return int(u), int(r), "a parameter", float("nan")
    return int(u), int(r), names[k], float(np.asarray(metrics[names[k]])[r, u])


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
    on the same run folder is refused (``RunFolderBusy``) before anything is written."""
    from pse_jax.runs import RunFolder

    paths = {str(p): p for p in [checkpoint_dir, *(c.folder for c in cells)]}
    locks = []
    try:
        for p in paths.values():
            locks.append(RunFolder(p).lock())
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
    state, compiled, compile_time, random_metrics = _compile_and_init(group, start.state)
    totals = _Totals.carried(start.timing, compile_time)
    loads = _train_chunks(group, compiled, state, start.manager, totals, bar)
    return _write_summaries(group, random_metrics, totals, loads, buffer_bytes)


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
        enable_compile_cache()
    num_cells, seeds, chunk = len(cells), exp.run.seeds, exp.run.log_every
    runs = num_cells * seeds

    learner = exp.learner()  # its update steps the envs with the params kept in the state
    seed_keys = jax.random.split(jax.random.PRNGKey(exp.run.seed), seeds)
    keys = jnp.tile(seed_keys, (num_cells, 1))
    per_cell = stack_params(
        [c.exp.env_params for c in cells]
    )  # run i: cell i // seeds, seed i % seeds
    params = jax.tree_util.tree_map(lambda x: jnp.repeat(x, seeds, axis=0), per_cell)
    shard = jax.device_count() > 1 and can_shard(runs)
    what = (
        f"{seeds} seeds" if num_cells == 1 else f"{runs} runs ({num_cells} cells x {seeds} seeds)"
    )
    if shard:  # JAX's SPMD over the run axis: the same jitted program, partitioned by its inputs
        keys, params = shard_seeds(keys), shard_seeds(params)
        print(f"{what} sharded over {jax.device_count()} devices", file=out, flush=True)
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


# ----------------------------------------------------------------------------------------------
# Memory plan
# ----------------------------------------------------------------------------------------------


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
    check_memory(what, _planned_bytes(compiled), runs)


# ----------------------------------------------------------------------------------------------
# Resume
# ----------------------------------------------------------------------------------------------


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
    from pse_jax.sharding import shard_seeds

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
    done_step, state, saved = store.restore_checkpoint(
        manager, group.abstract, warn=lambda m: print(f"warning: {m}", file=sys.stderr, flush=True)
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
        return _Start(manager, finished=[f.read_summary() for f in folders])
    timing = (saved or {}).get("timing", {})
    if state is not None and group.shard:
        state = shard_seeds(state)
    if state is not None:
        for folder in folders:
            folder.truncate_metrics(done_step)
        print(f"resuming from update {done_step}", file=out, flush=True)
    return _Start(manager, state, timing)


def _write_configs(group: _Group, fresh: bool) -> None:
    """Save each cell's config as trained from here on (``total_steps`` may have grown); a run
    starting from update 0 (``fresh``) drops the rows of any earlier try."""
    from omegaconf import OmegaConf

    from pse_jax.runs import CONFIG_FILE

    for cell, folder in zip(group.cells, group.folders):
        OmegaConf.save(OmegaConf.create(cell.exp.conf), folder.path / CONFIG_FILE)
    if fresh:  # initialised below, while the chunk compiles
        for folder in group.folders:
            if folder.metrics_path.exists():
                folder.metrics_path.unlink()


# ----------------------------------------------------------------------------------------------
# Compile and initialise
# ----------------------------------------------------------------------------------------------


def _compile_and_init(group: _Group, state):
    """Compile the chunk in a background thread while the state is initialised (unless
    restored) and the random-policy yardstick measured: XLA compiles with the GIL released.
    ``-> (state, compiled chunk, compile seconds, random-policy metrics per cell)``."""

    def compile_chunk():
        t0 = time.time()
        return group.step_chunk.lower(group.abstract).compile(), time.time() - t0

    compiling = _in_background(compile_chunk)
    if state is None:
        init_compiled = group.init.lower(group.keys, group.params).compile()
        try:
            _check_compiled_memory("initialising the learners", init_compiled, group.runs)
        except UsageError:
            compiling()  # an XLA compile must not be running when the interpreter exits
            raise
        state = init_compiled(group.keys, group.params)
    random_metrics = _random_policy(group)
    compiled, compile_time = compiling()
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


# ----------------------------------------------------------------------------------------------
# Loggers
# ----------------------------------------------------------------------------------------------


class MetricsLog(Protocol):
    """Where a run folder's CSV rows (``_rows``) go, a chunk at a time."""

    def write(self, rows: list[dict]) -> None: ...

    def close(self) -> None: ...


class CsvLog:
    """Rows appended to a run folder's ``metrics.csv`` (``RunFolder.append_metrics``)."""

    def __init__(self, folder):
        self.folder = folder

    def write(self, rows: list[dict]) -> None:
        self.folder.append_metrics(rows)

    def close(self) -> None:
        pass  # every write opens and closes the file


def open_loggers(logger: str, folder) -> list[MetricsLog]:
    """The loggers of one run folder under ``run.logger``: its CSV always, and with
    ``tensorboard`` also event files (``pse_jax.tensorboard.EventLog``)."""
    from pse_jax.tensorboard import EventLog

    logs: list[MetricsLog] = [CsvLog(folder)]
    if logger == "tensorboard":
        logs.append(EventLog(folder.path))
    return logs


# ----------------------------------------------------------------------------------------------
# The chunk loop
# ----------------------------------------------------------------------------------------------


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

    def after_chunk(self, done: int, state) -> None:
        """Save at the end of training or when ``checkpoint_every`` seconds have passed."""
        every = self.group.exp.run.checkpoint_every
        if done >= self.group.total_updates or time.time() - self.last_save >= every:
            self.save(done, state)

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
            disable=not group.exp.run.progress,
            file=sys.stderr,
            dynamic_ncols=True,
        )
    bar.update(start_update * group.runs * group.exp.alg.steps_per_update)
    return bar, own_bar


def _train_chunks(group: _Group, compiled, state, manager, totals: _Totals, bar) -> list[float]:
    """Run compiled chunks until the budget is done: log each chunk's rows, stop at a NaN or inf
    (``TrainingFault``), checkpoint at the cadence, show progress. The first Ctrl-C stops after
    the running chunk and saves it; a second one during a chunk keeps the last checkpoint.
    ``-> the 1-minute load average after each chunk`` (was the machine otherwise idle?)."""
    import jax
    import numpy as np

    start_update = int(np.asarray(state.update)[0])
    bar, own_bar = _progress_bar(group, bar, start_update)
    checkpoints = _Checkpoints(group, manager, totals, saved=start_update)
    loads = []
    stop = _GracefulStop()
    loggers = [open_loggers(group.exp.run.logger, f) for f in group.folders]
    try:
        while int(np.asarray(state.update)[0]) < group.total_updates:
            if stop.requested:
                raise KeyboardInterrupt
            t = time.time()
            new_state, metrics = compiled(state)
            state = None  # donated to the chunk: only its output is valid
            metrics = jax.device_get(metrics)
            jax.block_until_ready(new_state)
            elapsed = time.time() - t
            loads.append(os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan"))
            latest = _log_chunk(group, loggers, metrics, totals.train_time, elapsed)
            _check_fault(group, metrics, checkpoints.saved)
            state = new_state
            totals.train_time += elapsed
            totals.steps_done += group.steps_per_chunk
            checkpoints.after_chunk(int(np.asarray(state.update)[0]), state)
            _show_progress(bar, latest, group.metric_names, group.steps_per_chunk)
    except KeyboardInterrupt:  # keep the last finished chunk (the CSVs already hold it)
        if state is not None:  # None: a second Ctrl-C during a chunk, the last checkpoint stays
            checkpoints.on_interrupt(int(np.asarray(state.update)[0]), state)
        raise
    finally:
        stop.restore()
        if own_bar:
            bar.close()
        for logs in loggers:
            for log in logs:
                log.close()
    return loads


def _log_chunk(group: _Group, loggers, metrics: dict, trained_s: float, chunk_s: float) -> list:
    """Write each cell's rows of a chunk to its loggers; ``-> the rows of its last update``."""
    import jax

    seeds, latest = group.seeds, []
    for c, logs in enumerate(loggers):
        rows = _rows(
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


# ----------------------------------------------------------------------------------------------
# Summary
# ----------------------------------------------------------------------------------------------


def _write_summaries(
    group: _Group, random_metrics: list[dict], totals: _Totals, loads: list, buffer_bytes
) -> list[dict]:
    """Each cell's curves and ``summary.json`` from its ``metrics.csv``; ``-> summaries``."""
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
        summary = _summary(group, conf, folder, rows, rand, totals, loads, buffer_bytes)
        folder.write_summary(summary)
        summaries.append(summary)
    return summaries


def _summary(group: _Group, conf, folder, rows, rand, totals: _Totals, loads, buffer_bytes):
    """One cell's ``summary.json``: final metrics, the random policy's, timings and where its
    files are."""
    import numpy as np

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
        "final": {k: final_stats(rows, k) for k in metric_names},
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
            "mean": float(np.mean(loads)),
            "max": float(np.max(loads)),
            "cores": os.cpu_count(),
            "of": "this segment's chunks",
        }
        if loads
        else None,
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


def _in_background(fn):
    """Start ``fn()`` in a daemon thread (an interrupted process does not wait for it); returns
    a function that waits for its result, or raises its exception."""
    import threading

    box = {}

    def target():
        try:
            box["result"] = fn()
        except BaseException as e:  # noqa: BLE001  handed to the waiting thread
            box["error"] = e

    thread = threading.Thread(target=target, daemon=True)
    thread.start()

    def wait():
        while thread.is_alive():
            thread.join(0.1)  # a short timeout keeps Ctrl-C responsive
        if "error" in box:
            raise box["error"]
        return box["result"]

    return wait


def _checkpoint_config(cells: list[Cell]) -> dict:
    if len(cells) == 1:
        return cells[0].exp.conf
    return {"cells": [str(c.folder) for c in cells], "configs": [c.exp.conf for c in cells]}


def run(exp: Experiment, run_dir: Path, resuming: bool, out=sys.stdout) -> dict:
    """``python -m pse_jax.train``: one config, its seeds in one compiled call, into ``run_dir``."""
    conf, alg_cfg = exp.conf, exp.alg
    total_updates = group_updates(exp)
    print(
        f"pse_jax: env={conf['env']['name']} (noise {conf['env'].get('noise', 0)}) "
        f"alg={conf['alg']['name']} pse={alg_cfg.pse.mode} group={exp.group.size} elements | "
        f"{exp.run.seeds} seeds in one compiled call | {total_updates} updates x "
        f"{alg_cfg.steps_per_update} env steps = {total_updates * alg_cfg.steps_per_update:,} env "
        f"steps per seed | run folder {run_dir}",
        file=out,
        flush=True,
    )
    (summary,) = fit([Cell(exp, run_dir)], run_dir, resuming, out)
    metric_names = list(summary["final"])
    _print_summary(summary, metric_names, out)
    return summary


class _GracefulStop:
    """The first Ctrl-C asks the training loop to stop after the chunk it is running (so that no
    compiled call or checkpoint write is cut in half); a second one interrupts at once."""

    def __init__(self):
        import signal
        import threading

        self.requested = False
        self._previous = None
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum, frame):
        import signal

        self.requested = True
        signal.signal(signal.SIGINT, self._previous or signal.default_int_handler)

    def restore(self):
        import signal

        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None


MEMORY_SHARE = 0.8  # of the machine's memory a run may plan to use


def physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def tree_bytes(tree) -> int:
    """Bytes of every array leaf of ``tree`` (concrete or ``ShapeDtypeStruct``)."""
    import jax
    import numpy as np

    leaves = jax.tree_util.tree_leaves(tree)
    return int(sum(np.prod(x.shape, dtype=np.int64) * np.dtype(x.dtype).itemsize for x in leaves))


def check_memory(what: str, total: int, runs: int) -> None:
    """Refuse (``UsageError``) a plan of ``total`` bytes for ``runs`` runs that does not fit in
    ``MEMORY_SHARE`` of this machine's memory, naming how many runs would."""
    physical = physical_memory()
    if not physical or total <= MEMORY_SHARE * physical:
        return
    per_run = total / runs
    fits = int(MEMORY_SHARE * physical // per_run)
    raise UsageError(
        f"{what} would take about {total / 2**30:.1f} GiB for {runs} runs ({per_run / 2**20:.1f} "
        f"MiB each), more than {MEMORY_SHARE:.0%} of this machine's {physical / 2**30:.0f} GiB: at "
        f"most {fits} runs fit at once (lower seeds, or the cells of a sweep group, or the "
        "rollout: alg.num_envs, alg.rollout_len)"
    )


def _planned_bytes(compiled) -> int:
    """XLA's memory plan of a compiled call: its arguments, outputs and temporaries, less the
    outputs written into donated arguments' buffers (0 if unknown)."""
    use = compiled.memory_analysis()
    if use is None:
        return 0
    return (
        use.argument_size_in_bytes
        + use.output_size_in_bytes
        + use.temp_size_in_bytes
        - use.alias_size_in_bytes
    )


def replay_history(alg_cfg, env) -> str:
    """What an off-policy learner's buffer keeps of the real history under ``pse.replay``, and
    what the other option would keep at the same ``alg.buffer_size`` (the same memory)."""
    pcfg = getattr(alg_cfg, "pse", None)
    if not hasattr(alg_cfg, "buffer_size") or pcfg is None or not pcfg.augments:
        return ""
    size = env.group(pcfg.group).size
    if size < 2:
        return ""
    real = alg_cfg.buffer_size // alg_cfg.num_envs
    if pcfg.replay == "images":
        return (
            f": every image stored (pse.replay=images), the last {real // size} env steps per env; "
            f"pse.replay=real would keep {real} in the same memory"
        )
    return (
        f": real transitions (pse.replay=real), the last {real} env steps per env; "
        f"pse.replay=images would keep {real // size} in the same memory, or need {size}x it for "
        "as many"
    )


def replay_memory(abstract_state, seeds: int, out, history: str = "") -> int | None:
    """Bytes of the replay buffer per seed (``None`` without one); refuses what cannot fit in
    memory. ``history``: what the buffer keeps, appended to the line it prints
    (``replay_history``)."""
    if not hasattr(abstract_state, "buffer"):
        return None
    from train.replay import buffer_bytes

    per_seed = buffer_bytes(abstract_state.buffer) // seeds
    total = per_seed * seeds
    physical = physical_memory()
    if physical and total > MEMORY_SHARE * physical:
        raise UsageError(
            f"the replay buffers need {total / 2**30:.1f} GiB ({per_seed / 2**20:.0f} MiB per seed "
            f"x {seeds} seeds), more than this machine's {physical / 2**30:.0f} GiB allows: lower "
            "alg.buffer_size or seeds"
        )
    print(
        f"replay buffer {per_seed / 2**20:.0f} MiB per seed ({total / 2**20:.0f} MiB for {seeds} "
        f"seeds){history}",
        file=out,
        flush=True,
    )
    return per_seed


def _rows(
    metrics: dict, seeds: int, chunk: int, trained_s: float = 0.0, chunk_s: float = 0.0
) -> list[dict]:
    """CSV rows ``(seed, update, env_steps, wall_time_s, ...)`` from chunk metrics ``{name: [seeds,
    chunk]}``. ``wall_time_s``: training seconds (no compile) of the whole compiled group by the
    end of the update, ``trained_s`` before the chunk plus an equal part of its ``chunk_s`` per
    update; every run of the group shares it."""
    import numpy as np

    names = sorted(k for k in metrics if k not in ("env_steps", "update", PARAMS_FINITE))
    rows = []
    for u in range(chunk):
        wall = round(trained_s + chunk_s * (u + 1) / chunk, 4)
        for s in range(seeds):
            row = {
                "seed": s,
                "update": int(metrics["update"][s, u]),
                "env_steps": int(metrics["env_steps"][s, u]),
                "wall_time_s": wall,
            }
            row.update({k: float(np.asarray(metrics[k])[s, u]) for k in names})
            rows.append(row)
    return rows


def _print_summary(summary: dict, names: list[str], out) -> None:
    seeds = summary["seeds"]
    print(
        f"\nresult (mean over {seeds} seeds [95 % interval]; random policy for comparison)",
        file=out,
    )
    for k in names:
        f = summary["final"][k]
        low, high = f.get("ci95", (float("nan"), float("nan")))
        print(
            f"  {k:<16} {f['mean']:9.3f} [{low:.3f}, {high:.3f}]   random "
            f"{summary['random_policy'][k]:9.3f}",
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


# ----------------------------------------------------------------------------------------------
# Entry point
# ----------------------------------------------------------------------------------------------


def read_saved_config(path: Path) -> dict:
    """A run folder's ``config.yaml`` as a dict; ``UsageError`` when it is not
    one this CLI wrote."""
    import yaml

    try:
        saved = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        why = type(e).__name__
        raise UsageError(
            f"cannot read {path.parent}: its config.yaml is not valid YAML ({why})"
        ) from None
    needed = {
        "env": "name",
        "alg": "name",
        "pse": "mode",
    }  # what resume_config chooses the groups by
    missing = [
        f"{k}.{v}"
        for k, v in needed.items()
        if not isinstance(saved, dict) or not isinstance(saved.get(k), dict) or v not in saved[k]
    ]
    if missing:
        raise UsageError(
            f"cannot read {path.parent}: its config.yaml has no {missing[0]} (is it a run folder?)"
        )
    return saved


def check_new_folder(path: Path, what: str) -> None:
    """Refuse (``UsageError``) a new run's or sweep's folder that is a file, holds anything, or
    cannot be created; creates it (empty) otherwise."""
    if path.exists() and not path.is_dir():
        raise UsageError(f"out={path} is a file, not a folder: pick another out=")
    if path.is_dir() and any(path.iterdir()):
        if (path / "config.yaml").exists() or (path / "sweep.yaml").exists():
            raise UsageError(f"{path} already holds a {what}: pick another out= or resume={path}")
        raise UsageError(f"{path} exists and is not empty (not a {what} folder): pick another out=")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create the {what} folder {path}: {e.strerror}") from None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    run_dir = None

    def action():
        nonlocal run_dir
        if "--help" in argv or "-h" in argv:
            print(__doc__.strip())
            return
        if "--cfg" in argv:  # print the composed config (every option and its default) and stop
            import yaml

            conf = compose([a for a in argv if a not in ("--cfg", "job")])
            print(yaml.safe_dump(conf, sort_keys=False), end="")
            return
        resume = next((a.partition("=")[2] for a in argv if a.startswith("resume=")), None)
        if resume:
            run_dir = Path(resume)
            saved = run_dir / "config.yaml"
            if not saved.exists():
                raise UsageError(
                    f"cannot resume {run_dir}: no config.yaml there (is it a run folder?)"
                )
            run(build(resume_config(read_saved_config(saved), argv)), run_dir, resuming=True)
            return
        exp = build(compose(argv))  # validated before the file system is touched
        run_dir = Path(exp.run.out) if exp.run.out else default_run_dir(exp.conf)
        check_new_folder(run_dir, "run")
        try:
            run(exp, run_dir, resuming=False)
        except (UsageError, ConfigError):  # a new run refused before training leaves no folder
            if run_dir.is_dir() and not (run_dir / "metrics.csv").exists():
                import shutil

                shutil.rmtree(run_dir)  # it was empty or absent (check_new_folder): all is ours
            raise

    # Every finished chunk is already checkpointed (Orbax finalises a step atomically).
    return run_command(
        action, lambda: f"python -m pse_jax.train resume={run_dir}" if run_dir else ""
    )


if __name__ == "__main__":
    sys.exit(main())
