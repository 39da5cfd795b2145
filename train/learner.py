"""The one shape every algorithm's learner has, and the whole run as one ``lax.scan``."""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax

from envs.core import Environment


class Learner(NamedTuple):
    """What ``make_learner(cfg, env, env_params)`` of every algorithm returns.

    ``init(key) -> state`` and ``update(state) -> (state, metrics)`` are pure and jittable (one
    update: rollout, then gradient steps); seeds are a ``vmap`` axis of either. ``greedy(state)
    -> (carry, act)`` is the trained policy without exploration for one env, from a single
    seed's state: ``act(carry, obs[N, d]) -> (carry, env actions)``.
    """

    init: Callable
    update: Callable
    cfg: Any
    env: Environment
    greedy: Callable


def scan_updates(learner: Learner, num_updates: int) -> Callable:
    """``train(key) -> (state, metrics[num_updates])``: a whole run as one ``lax.scan``."""

    def train(key):
        return jax.lax.scan(lambda state, _: learner.update(state), learner.init(key), None, num_updates)

    return train
