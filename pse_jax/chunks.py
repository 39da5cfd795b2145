"""The compiled chunk a group trains by: ``chunk`` updates of every run in one call
(``jit(vmap(scan(update)))``), how many runs share a ``vmap``, and the checks of its output for
NaN and inf."""

from __future__ import annotations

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
