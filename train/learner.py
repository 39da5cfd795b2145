"""The one shape every algorithm's learner has, and the whole run as one ``lax.scan``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from envs.core import Environment


class Learner(NamedTuple):
    """What ``make_learner(cfg, env, env_params)`` of every algorithm returns.

    ``init(key) -> state`` and ``update(state, step=None) -> (state, metrics)`` are pure and
    jittable (one update: rollout, then gradient steps); seeds are a ``vmap`` axis of either.
    ``step``, the number of updates done, may be passed unbatched (``in_axes=None``): under a
    vmap over seeds a ``lax.cond`` on the state's own batched counter becomes a select that runs
    both branches (the adaptive remeasurement every update instead of every tenth). ``greedy(state)
    -> (carry, act)`` is the trained policy without exploration for one env, from a single
    seed's state: ``act(carry, obs[N, d]) -> (carry, env actions)``; ``explore`` (below) is the
    same with exploration.
    """

    init: Callable
    update: Callable
    cfg: Any
    env: Environment
    greedy: Callable
    # rows a gradient step's network passes read for one run (MAPPO: every agent's copy under
    # every group element of a minibatch's samples); 0 when not counted. Decides how many runs
    # a compiled call vmaps together (``pse_jax.chunks.vmap_block``).
    batch_rows: int = 0
    # ``params(state)``: the trained parameters of a state, checked for NaN and inf after every
    # update (``pse_jax.chunks.first_fault``); ``None``: not checked
    params: Callable | None = None
    # ``explore(state) -> (carry, act)``: the policy as it acts in training, for one env, from a
    # single seed's state: ``act(carry, key, obs[N, d]) -> (carry, env actions)`` (sampled from
    # the policy, QMIX's final epsilon, MADDPG's exploration noise); ``None``: not available
    explore: Callable | None = None


def scan_updates(learner: Learner, num_updates: int) -> Callable:
    """``train(key) -> (state, metrics[num_updates])``: a whole run as one ``lax.scan``. The
    update count is a carry of its own, unbatched under a vmap of ``train`` over seeds."""

    def train(key):
        def body(carry, _):
            state, step = carry
            state, metrics = learner.update(state, step)
            return (state, step + 1), metrics

        (state, _), metrics = jax.lax.scan(
            body, (learner.init(key), jnp.zeros((), jnp.int32)), None, num_updates
        )
        return state, metrics

    return train
