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
    import jax
    import jax.numpy as jnp
    import numpy as np
    from omegaconf import OmegaConf
    from tqdm import tqdm

    from envs.core import stack_params
    from envs.rollout import random_policy_metrics
    from pse_jax.runs import (
        CONFIG_FILE,
        CURVES_FILE,
        SUMMARY_FILE,
        RunFolder,
        final_stats,
        plot_curves,
        software_versions,
    )
    from pse_jax.sharding import can_shard, seed_sharding, shard_seeds
    from pse_jax.tensorboard import EventLog

    exp = cells[0].exp
    env, alg_cfg = exp.env, exp.alg
    if exp.run.compile_cache:
        enable_compile_cache()
    folders = [RunFolder(c.folder) for c in cells]
    store = RunFolder(checkpoint_dir)

    num_cells, seeds, chunk = len(cells), exp.run.seeds, exp.run.log_every
    runs = num_cells * seeds
    total_updates = group_updates(exp)
    steps_per_update = alg_cfg.steps_per_update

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
    buffer_bytes = replay_memory(abstract, runs, out, replay_history(alg_cfg, env))
    check_memory(
        "the learner states", tree_bytes(abstract), runs
    )  # once: a chunk updates them in place

    # sharded: every leaf of the state and the metrics carries the run axis; pinning both sides
    # keeps the outputs placed as the inputs were, so the compiled chunk accepts its own output
    placement = dict(in_shardings=seed_sharding(), out_shardings=seed_sharding()) if shard else {}
    block = vmap_block(exp.run.vmap_runs, learner, runs, shard)
    # the state is donated: a chunk updates it in place (the replay buffers would
    # be copied otherwise)
    step_chunk = jax.jit(chunk_program(learner, chunk, runs, block), donate_argnums=0, **placement)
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
    state, timing = None, {}
    if resuming:
        done_step, state, saved = store.restore_checkpoint(
            manager, abstract, warn=lambda m: print(f"warning: {m}", file=sys.stderr, flush=True)
        )
        if state is not None and done_step > total_updates:
            raise UsageError(
                f"cannot resume {store.path} with total_steps={exp.run.total_steps}: it has done "
                f"{done_step} updates ({done_step * steps_per_update:,} env steps per seed) already"
            )
        if (
            state is not None
            and done_step == total_updates
            and all((f.path / SUMMARY_FILE).exists() for f in folders)
        ):
            print(
                f"{store.path} is finished (update {done_step}): nothing left to train",
                file=out,
                flush=True,
            )
            return [f.read_summary() for f in folders]
        timing = (saved or {}).get("timing", {})
        if state is not None and shard:
            state = shard_seeds(state)
        if state is not None:
            for folder in folders:
                folder.truncate_metrics(done_step)
            print(f"resuming from update {done_step}", file=out, flush=True)
    for cell, folder in zip(
        cells, folders
    ):  # the config trained from here on (total_steps may have grown)
        OmegaConf.save(OmegaConf.create(cell.exp.conf), folder.path / CONFIG_FILE)
    if state is None:  # initialised below, while the chunk compiles
        for folder in folders:
            if folder.metrics_path.exists():
                folder.metrics_path.unlink()

    # the chunk compiles (from the state's shapes) in a thread while the state is initialised
    # and the random-policy yardstick measured: XLA compiles with the GIL released
    def compile_chunk():
        t0 = time.time()
        return step_chunk.lower(abstract).compile(), time.time() - t0

    compiling = _in_background(compile_chunk)
    if state is None:
        init_compiled = init.lower(keys, params).compile()
        try:
            check_memory("initialising the learners", _planned_bytes(init_compiled), runs)
        except UsageError:
            compiling()  # an XLA compile must not be running when the interpreter exits
            raise
        state = init_compiled(keys, params)
    random_fn = jax.jit(
        lambda p: random_policy_metrics(env, p, jax.random.PRNGKey(RANDOM_BASELINE_SEED))
    )
    random_metrics = [{k: float(v) for k, v in random_fn(c.exp.env_params).items()} for c in cells]
    compiled, compile_time = compiling()
    check_memory("a compiled chunk's buffers", _planned_bytes(compiled), runs)

    start_update = int(np.asarray(state.update)[0])
    metric_names = (
        ["episode_return", env.task_metric, "episode_length"]
        if env.task_metric
        else ["episode_return"]
    )
    steps_per_chunk = runs * chunk * steps_per_update
    own_bar = bar is None
    if own_bar:
        bar = tqdm(
            total=group_steps(cells),
            unit="step",
            unit_scale=True,
            disable=not exp.run.progress,
            file=sys.stderr,
            dynamic_ncols=True,
        )
    bar.update(start_update * runs * steps_per_update)  # what a resumed run has done already
    # totals over every segment of a resumed run (kept in each checkpoint)
    train_time, steps_done = timing.get("train_time_s", 0.0), timing.get("env_steps", 0)
    compile_time += timing.get("compile_time_s", 0.0)
    segments = timing.get("segments", 0) + 1

    def checkpoint_json():
        return {
            **_checkpoint_config(cells),
            "timing": {
                "train_time_s": train_time,
                "compile_time_s": compile_time,
                "env_steps": steps_done,
                "segments": segments,
            },
        }

    saved, last_save = start_update, time.time()
    loads = []  # the 1-minute load average after each chunk: was the machine otherwise idle?
    stop = _GracefulStop()
    events = [EventLog(f.path) for f in folders] if exp.run.logger == "tensorboard" else None
    try:
        while int(np.asarray(state.update)[0]) < total_updates:
            if stop.requested:
                raise KeyboardInterrupt
            t = time.time()
            new_state, metrics = compiled(state)
            state = None  # donated to the chunk: only its output is valid
            metrics = jax.device_get(metrics)
            jax.block_until_ready(new_state)
            elapsed = time.time() - t
            latest = []
            loads.append(os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan"))
            for c, folder in enumerate(folders):
                rows = _rows(
                    jax.tree_util.tree_map(lambda x: x[c * seeds : (c + 1) * seeds], metrics),
                    seeds,
                    chunk,
                    train_time,
                    elapsed,
                )
                folder.append_metrics(rows)
                if events is not None:
                    events[c].write(rows)
                latest += rows[-seeds:]
            fault = first_fault(metrics, env.metric_names)
            if (
                fault is not None
            ):  # the diverged state is not saved: the last checkpoint is the last good one
                raise TrainingFault(_fault_message(fault, saved, cells, seeds, metrics, store.path))
            state = new_state
            train_time += elapsed
            steps_done += steps_per_chunk
            done = int(np.asarray(state.update)[0])
            if done >= total_updates or time.time() - last_save >= exp.run.checkpoint_every:
                store.save_checkpoint(manager, done, state, checkpoint_json())
                saved, last_save = done, time.time()
            with warnings.catch_warnings():  # no episode finished yet in this chunk
                warnings.simplefilter("ignore", RuntimeWarning)
                shown = {k: np.nanmean([r[k] for r in latest]) for k in metric_names}
            bar.set_postfix({k.replace("episode_", ""): f"{v:.3f}" for k, v in shown.items()})
            bar.update(steps_per_chunk)
    except KeyboardInterrupt:  # keep the last finished chunk (the CSVs already hold it)
        if state is not None:  # None: a second Ctrl-C during a chunk, the last checkpoint stays
            done = int(np.asarray(state.update)[0])
            if done != saved:
                store.save_checkpoint(manager, done, state, checkpoint_json())
        raise
    finally:
        stop.restore()
        if own_bar:
            bar.close()
        for log in events or ():
            log.close()

    summaries = []
    for cell, folder, rand in zip(cells, folders, random_metrics):
        conf = cell.exp.conf
        rows = folder.read_metrics()
        plot_curves(
            [(f"{conf['alg']['name']} pse={conf['pse']['mode']}", rows)],
            metric_names,
            folder.path / CURVES_FILE,
            rand,
        )
        summary = {
            "env": conf["env"]["name"],
            "alg": conf["alg"]["name"],
            "pse": conf["pse"]["mode"],
            "noise": conf["env"].get("noise"),
            "seeds": seeds,
            "updates": total_updates,
            "env_steps_per_seed": total_updates * steps_per_update,
            "task_metric": env.task_metric or None,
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
            "segments": segments,
            "env_steps_per_s": steps_done / train_time if train_time > 0 else None,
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
            "checkpoint": str(store.path / "checkpoints"),
            "curves": str(folder.path / CURVES_FILE),
            "software": software_versions(),
        }
        if runs > seeds:
            summary["compiled_with"] = (
                f"{num_cells} cells x {seeds} seeds in one compiled call; timings are the group's"
            )
        folder.write_summary(summary)
        summaries.append(summary)
    return summaries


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
