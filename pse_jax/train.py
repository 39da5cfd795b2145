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

from pse_jax.cli import UsageError, compose, make_env, resolve

# ----------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------


def build(conf: dict):
    """``(env, env_params, alg_config, run options)`` from a resolved config dict; raises UsageError."""
    from pse_jax.pse import PSEConfig
    from train import algorithm

    alg_kw = dict(conf["alg"])
    alg_name = alg_kw.pop("name")
    total = conf["total_steps"]
    if not isinstance(total, (int, float)) or total <= 0 or float(total) != int(total):
        raise UsageError(f"total_steps must be a positive whole number of env steps, got {total!r}")
    seeds = conf["seeds"]
    if not isinstance(seeds, int) or seeds < 1:
        raise UsageError(f"seeds must be a positive integer, got {seeds!r}")
    if not isinstance(conf["log_every"], int) or conf["log_every"] < 1:
        raise UsageError(f"log_every must be a positive integer, got {conf['log_every']!r}")
    every = conf.get("checkpoint_every", 0)
    if not isinstance(every, (int, float)) or isinstance(every, bool) or every < 0:
        raise UsageError(f"checkpoint_every must be a number of seconds >= 0, got {every!r}")
    env, env_params = make_env(conf["env"])
    try:
        config_cls, module = algorithm(alg_name)
        fields = {f for f in config_cls.__dataclass_fields__}
        unknown = sorted(set(alg_kw) - fields)
        if unknown:
            raise ValueError(f"alg {alg_name!r} has no option {', '.join(unknown)}")
        alg_kw = {k: tuple(v) if isinstance(v, list) else v for k, v in alg_kw.items()}
        check_types(config_cls(), alg_kw, "alg")
        pse_kw = dict(conf["pse"])
        unknown = sorted(set(pse_kw) - set(PSEConfig.__dataclass_fields__))
        if unknown:
            raise ValueError(f"pse has no option {', '.join(unknown)}")
        check_types(PSEConfig(), pse_kw, "pse")
        alg_cfg = config_cls(total_steps=int(total), pse=PSEConfig(**pse_kw), **alg_kw)
        env.group(alg_cfg.pse.group)  # builds and validates the group against the env's layout
    except (ValueError, TypeError) as e:
        raise UsageError(str(e)) from None
    return env, env_params, alg_cfg, module


def check_types(defaults, values: dict, where: str) -> None:
    """Reject a value whose type does not match the default's (``alg.lr=x``)."""
    for k, v in values.items():
        d = getattr(defaults, k)
        if isinstance(v, str) and "str" in str(type(defaults).__dataclass_fields__[k].type):
            ok = True
        elif isinstance(d, bool):
            ok = isinstance(v, bool)
        elif isinstance(d, int):
            ok = isinstance(v, int) and not isinstance(v, bool)
        elif isinstance(d, float):
            ok = isinstance(v, (int, float)) and not isinstance(v, bool)
        elif isinstance(d, tuple):
            ok = isinstance(v, tuple) and all(isinstance(x, int) for x in v)
        else:
            ok = True
        if not ok:
            raise ValueError(f"{where}.{k} must be {type(d).__name__} like {d!r}, got {v!r}")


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


def run(conf: dict, run_dir: Path, resuming: bool, out=sys.stdout) -> dict:
    import jax
    import numpy as np
    from omegaconf import OmegaConf
    from tqdm import tqdm

    from pse_jax.runs import CONFIG_FILE, CURVES_FILE, RunFolder, final_stats, plot_curves
    from pse_jax.sharding import can_shard, shard_seeds
    from train.common import random_policy_metrics

    env, env_params, alg_cfg, module = build(conf)
    if conf.get("compile_cache", False):
        enable_compile_cache()
    folder = RunFolder(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(OmegaConf.create(conf), run_dir / CONFIG_FILE)

    seeds, chunk = conf["seeds"], conf["log_every"]
    num_chunks = -(-alg_cfg.num_updates // chunk)
    total_updates = num_chunks * chunk
    steps_per_update = alg_cfg.steps_per_update
    pse_mode = alg_cfg.pse.mode
    group = env.group(alg_cfg.pse.group)
    print(
        f"pse_jax: env={conf['env']['name']} (noise {conf['env'].get('noise', 0)}) alg={conf['alg']['name']} "
        f"pse={pse_mode} group={group.size} elements | {seeds} seeds in one compiled call | "
        f"{total_updates} updates x {steps_per_update} env steps = {total_updates * steps_per_update:,} "
        f"env steps per seed | run folder {run_dir}",
        file=out,
        flush=True,
    )

    learner = module.make_learner(alg_cfg, env, env_params)
    keys = jax.random.split(jax.random.PRNGKey(conf["seed"]), seeds)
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

    def chunk_fn(states):
        def body(s, _):
            return learner.update(s)

        return jax.lax.scan(body, states, None, chunk)

    step_chunk = jax.jit(jax.vmap(chunk_fn))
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
        for k, v in jax.jit(lambda k: random_policy_metrics(env, env_params, k))(jax.random.PRNGKey(12345)).items()
    }
    t0 = time.time()
    compiled = step_chunk.lower(state).compile()
    compile_time = time.time() - t0

    start_update = int(np.asarray(state.update)[0])
    metric_names = ["episode_return", env.task_metric, "episode_length"] if env.task_metric else ["episode_return"]
    bar = tqdm(
        total=total_updates, initial=start_update, unit="upd", disable=not conf.get("progress", True),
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
            if done >= total_updates or time.time() - last_save >= conf.get("checkpoint_every", 0):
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
        resume = next((a.partition("=")[2] for a in argv if a.startswith("resume=")), None)
        if resume:
            from omegaconf import OmegaConf

            run_dir = Path(resume)
            saved = run_dir / "config.yaml"
            if not saved.exists():
                raise UsageError(f"cannot resume {run_dir}: no config.yaml there (is it a run folder?)")
            conf = resolve(OmegaConf.load(saved))
            for a in argv:  # a resumed run keeps its config; only the budget may grow
                key, _, value = a.partition("=")
                if key == "total_steps":
                    try:
                        conf["total_steps"] = float(value)
                    except ValueError:
                        raise UsageError(f"total_steps must be a positive whole number of env steps, got {value!r}") from None
                elif key not in ("resume", "progress"):
                    raise UsageError(f"{key} cannot change on resume (the run keeps its saved config)")
                elif key == "progress":
                    conf["progress"] = value.lower() in ("1", "true", "yes")
            run(conf, run_dir, resuming=True)
        else:
            conf = resolve(compose(argv, "config"))
            run_dir = Path(conf["out"]) if conf.get("out") else default_run_dir(conf)
            build(conf)  # validate before touching the file system
            if (run_dir / "metrics.csv").exists():
                raise UsageError(f"run folder {run_dir} already holds a run: pick another out= or resume={run_dir}")
            run(conf, run_dir, resuming=False)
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
