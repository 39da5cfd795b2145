"""``python -m pse_jax.train env=wildlife alg=mappo pse=pse seeds=4 ...``: train, log, checkpoint.

The host loop only logs, checkpoints and shows progress: each tick runs one compiled chunk of
``log_every`` updates for every seed at once (``jit(vmap(scan(update)))``). Bad input exits with
status 2 and one line on stderr. Ctrl-C saves the last finished chunk; ``resume=<run folder>``
continues from it and ends where an uninterrupted run would.
"""

from __future__ import annotations

import datetime
import os
import sys
import time
import warnings
from pathlib import Path

from pse_jax.experiment import Experiment, UsageError, build, compose, resume_config

RANDOM_BASELINE_SEED = 12345  # the random-policy yardstick in every summary: one fixed draw for all runs

def default_run_dir(conf: dict) -> Path:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{conf['env']['name']}-{conf['alg']['name']}-{conf['pse']['mode']}-{stamp}"


# ----------------------------------------------------------------------------------------------
# Training
# ----------------------------------------------------------------------------------------------


def enable_compile_cache() -> None:
    import jax

    cache = os.environ.get("PSE_JAX_CACHE", os.path.expanduser("~/.cache/pse_jax/xla"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def run(exp: Experiment, run_dir: Path, resuming: bool, out=sys.stdout) -> dict:
    import jax
    import numpy as np
    from omegaconf import OmegaConf
    from tqdm import tqdm

    from pse_jax.runs import CONFIG_FILE, CURVES_FILE, RunFolder, final_stats, plot_curves
    from pse_jax.sharding import can_shard, shard_seeds
    from envs.rollout import random_policy_metrics

    conf, env, env_params, alg_cfg = exp.conf, exp.env, exp.env_params, exp.alg
    if exp.run.compile_cache:
        enable_compile_cache()
    folder = RunFolder(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(OmegaConf.create(conf), run_dir / CONFIG_FILE)

    seeds, chunk = exp.run.seeds, exp.run.log_every
    num_chunks = -(-alg_cfg.num_updates // chunk)
    total_updates = num_chunks * chunk
    steps_per_update = alg_cfg.steps_per_update
    pse_mode = alg_cfg.pse.mode
    group = exp.group
    print(
        f"pse_jax: env={conf['env']['name']} (noise {conf['env'].get('noise', 0)}) alg={conf['alg']['name']} "
        f"pse={pse_mode} group={group.size} elements | {seeds} seeds in one compiled call | "
        f"{total_updates} updates x {steps_per_update} env steps = {total_updates * steps_per_update:,} "
        f"env steps per seed | run folder {run_dir}",
        file=out,
        flush=True,
    )

    learner = exp.learner()
    keys = jax.random.split(jax.random.PRNGKey(exp.run.seed), seeds)
    shard = jax.device_count() > 1 and can_shard(seeds)
    if shard:  # JAX's SPMD over the seed axis: the same jitted program, partitioned by its inputs
        keys = shard_seeds(keys)
        print(f"seeds sharded over {jax.device_count()} devices", file=out, flush=True)
    elif jax.device_count() > 1:
        print(
            f"{seeds} seeds do not split over {jax.device_count()} devices: running on one "
            f"(use a multiple of {jax.device_count()} to shard)",
            file=out, flush=True,
        )
    init = jax.jit(jax.vmap(learner.init))
    buffer_bytes = replay_memory(jax.eval_shape(init, keys), seeds, out)

    def chunk_fn(state, start):
        def body(carry, _):
            s, step = carry
            s, metrics = learner.update(s, step)
            return (s, step + 1), metrics

        (state, _), metrics = jax.lax.scan(body, (state, start), None, chunk)
        return state, metrics

    # every seed has done the same number of updates: passed unbatched, so that the learners'
    # lax.cond s stay branches under the vmap over seeds (train/learner.py)
    step_chunk = jax.jit(lambda states: jax.vmap(chunk_fn, in_axes=(0, None))(states, states.update[0]))
    manager = folder.checkpoint_manager()
    state = None
    if resuming:
        abstract = jax.eval_shape(init, keys)
        done_step, state = folder.restore_checkpoint(manager, abstract)
        if state is not None and shard:
            state = shard_seeds(state)
        if state is not None:
            folder.truncate_metrics(done_step)
            print(f"resuming from update {done_step}", file=out, flush=True)
    if state is None:
        state = init(keys)
        if folder.metrics_path.exists():
            folder.metrics_path.unlink()

    random_metrics = {
        k: float(v)
        for k, v in jax.jit(lambda k: random_policy_metrics(env, env_params, k))(jax.random.PRNGKey(RANDOM_BASELINE_SEED)).items()
    }
    t0 = time.time()
    compiled = step_chunk.lower(state).compile()
    compile_time = time.time() - t0

    start_update = int(np.asarray(state.update)[0])
    metric_names = ["episode_return", env.task_metric, "episode_length"] if env.task_metric else ["episode_return"]
    bar = tqdm(
        total=total_updates, initial=start_update, unit="upd", disable=not exp.run.progress,
        file=sys.stderr, dynamic_ncols=True,
    )
    train_time, steps_done = 0.0, 0
    saved, last_save = start_update, time.time()
    stop = _GracefulStop()
    try:
        while int(np.asarray(state.update)[0]) < total_updates:
            if stop.requested:
                raise KeyboardInterrupt
            t = time.time()
            new_state, metrics = compiled(state)
            metrics = jax.device_get(metrics)
            jax.block_until_ready(new_state)
            train_time += time.time() - t
            state = new_state
            rows = _rows(metrics, seeds, chunk)
            folder.append_metrics(rows)
            done = int(np.asarray(state.update)[0])
            if done >= total_updates or time.time() - last_save >= exp.run.checkpoint_every:
                folder.save_checkpoint(manager, done, state, conf)
                saved, last_save = done, time.time()
            steps_done += seeds * chunk * steps_per_update
            with warnings.catch_warnings():  # no episode finished yet in this chunk
                warnings.simplefilter("ignore", RuntimeWarning)
                shown = {k: np.nanmean([r[k] for r in rows[-seeds:]]) for k in metric_names}
            bar.set_postfix({k.replace("episode_", ""): f"{v:.3f}" for k, v in shown.items()})
            bar.update(chunk)
    except KeyboardInterrupt:  # keep the last finished chunk (the CSV already holds it)
        done = int(np.asarray(state.update)[0])
        if done != saved:
            folder.save_checkpoint(manager, done, state, conf)
        raise
    finally:
        stop.restore()
        bar.close()

    rows = folder.read_metrics()
    plot_curves([(f"{conf['alg']['name']} pse={pse_mode}", rows)], metric_names, run_dir / CURVES_FILE, random_metrics)
    summary = {
        "env": conf["env"]["name"],
        "alg": conf["alg"]["name"],
        "pse": pse_mode,
        "noise": conf["env"].get("noise"),
        "seeds": seeds,
        "updates": total_updates,
        "env_steps_per_seed": total_updates * steps_per_update,
        "final": {k: final_stats(rows, k) for k in metric_names},
        "final_is": "mean over the last 10% of updates per seed, then mean/std over seeds",
        "random_policy": {k: random_metrics[k] for k in metric_names},
        "wall_time_s": train_time + compile_time,
        "compile_time_s": compile_time,
        "train_time_s": train_time,
        "env_steps_per_s": steps_done / train_time if train_time > 0 else None,
        "replay_buffer_bytes_per_seed": buffer_bytes,
        "run_dir": str(run_dir),
        "checkpoint": str(run_dir / "checkpoints"),
        "curves": str(run_dir / CURVES_FILE),
    }
    folder.write_summary(summary)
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


def replay_memory(abstract_state, seeds: int, out) -> int | None:
    """Bytes of the replay buffer per seed (``None`` without one); refuses what cannot fit in memory."""
    if not hasattr(abstract_state, "buffer"):
        return None
    from train.replay import buffer_bytes

    per_seed = buffer_bytes(abstract_state.buffer) // seeds
    total = per_seed * seeds
    try:
        physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        physical = None
    if physical and total > 0.8 * physical:
        raise UsageError(
            f"the replay buffers need {total / 2**30:.1f} GiB ({per_seed / 2**20:.0f} MiB per seed x {seeds} seeds), "
            f"more than this machine's {physical / 2**30:.0f} GiB allows: lower alg.buffer_size or seeds"
        )
    print(f"replay buffer {per_seed / 2**20:.0f} MiB per seed ({total / 2**20:.0f} MiB for {seeds} seeds)", file=out, flush=True)
    return per_seed


def _rows(metrics: dict, seeds: int, chunk: int) -> list[dict]:
    """CSV rows ``(seed, update, ...)`` from chunk metrics ``{name: [seeds, chunk]}``."""
    import numpy as np

    names = sorted(k for k in metrics if k not in ("env_steps", "update"))
    rows = []
    for u in range(chunk):
        for s in range(seeds):
            row = {"seed": s, "update": int(metrics["update"][s, u]), "env_steps": int(metrics["env_steps"][s, u])}
            row.update({k: float(np.asarray(metrics[k])[s, u]) for k in names})
            rows.append(row)
    return rows


def _print_summary(summary: dict, names: list[str], out) -> None:
    print("\nresult (mean ± std over seeds; random policy for comparison)", file=out)
    for k in names:
        f = summary["final"][k]
        print(f"  {k:<16} {f['mean']:9.3f} ± {f['std']:.3f}   random {summary['random_policy'][k]:9.3f}", file=out)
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


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    run_dir = None
    try:
        if "--cfg" in argv:  # print the composed config (every option and its default) and stop
            import yaml

            print(yaml.safe_dump(compose([a for a in argv if a not in ("--cfg", "job")]), sort_keys=False), end="")
            return 0
        resume = next((a.partition("=")[2] for a in argv if a.startswith("resume=")), None)
        if resume:
            import yaml

            run_dir = Path(resume)
            saved = run_dir / "config.yaml"
            if not saved.exists():
                raise UsageError(f"cannot resume {run_dir}: no config.yaml there (is it a run folder?)")
            exp = build(resume_config(yaml.safe_load(saved.read_text()), argv))
            run(exp, run_dir, resuming=True)
        else:
            exp = build(compose(argv))  # validated before the file system is touched
            run_dir = Path(exp.run.out) if exp.run.out else default_run_dir(exp.conf)
            if (run_dir / "metrics.csv").exists():
                raise UsageError(f"run folder {run_dir} already holds a run: pick another out= or resume={run_dir}")
            run(exp, run_dir, resuming=False)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Every finished chunk is already checkpointed (Orbax finalises a step atomically).
        hint = f": continue with  python -m pse_jax.train resume={run_dir}" if run_dir else ""
        print(f"\ninterrupted{hint}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
