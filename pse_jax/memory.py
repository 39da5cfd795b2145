"""The memory plan of a compiled group: learner states, replay buffers and XLA's own plan, each
refused in one line (``UsageError``) before it can exhaust the machine."""

from __future__ import annotations

import os

from pse_jax.errors import UsageError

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


def how_many_fit(total: int, count: int) -> int | None:
    """``None`` when a plan of ``total`` bytes for ``count`` alike parts (runs, episodes) fits in
    ``MEMORY_SHARE`` of this machine's memory (or the memory is unknown); else how many fit."""
    physical = physical_memory()
    if not physical or total <= MEMORY_SHARE * physical:
        return None
    return int(MEMORY_SHARE * physical // (total / count))


def check_memory(what: str, total: int, runs: int) -> None:
    """Refuse (``UsageError``) a plan of ``total`` bytes for ``runs`` runs that does not fit in
    ``MEMORY_SHARE`` of this machine's memory, naming how many runs would."""
    fits = how_many_fit(total, runs)
    if fits is None:
        return
    physical, per_run = physical_memory(), total / runs
    raise UsageError(
        f"{what} would take about {total / 2**30:.1f} GiB for {runs} runs ({per_run / 2**20:.1f} "
        f"MiB each), more than {MEMORY_SHARE:.0%} of this machine's {physical / 2**30:.0f} GiB: at "
        f"most {fits} runs fit at once (lower seeds, or the cells of a sweep group, or the "
        "rollout: alg.num_envs, alg.rollout_len)"
    )


def planned_bytes(compiled) -> int:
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
