"""Replay for the off-policy learners: flashbax trajectory buffers of ``Transition`` records.

Each env (and, with ``pse.replay=images``, each transformed copy of an env's stream) is one row
of the buffer's time axis, so consecutive steps stay consecutive: QMIX samples sequences of
``seq_len`` steps for its recurrent network, MADDPG single steps (``seq_len=1``). By default
(``pse.replay=real``) the buffer holds real transitions only and the learners make images when
a batch is drawn (``train.offpolicy.loss_images``), so at equal capacity it keeps the whole real
history. ``pse.replay=images`` adds every rollout together with its ``|G| - 1`` transformed
copies (supplement §6) at the same capacity, so the buffer holds ``|G|`` times fewer distinct
real steps — the paper's setting.

Memory: a buffer is allocated whole at ``init``; ``buffer_bytes`` is its size (per seed; with
seeds as a vmap axis the total is that times the number of seeds).
"""

from __future__ import annotations

from typing import NamedTuple

import flashbax as fbx
import jax
import jax.numpy as jnp

from envs.rollout import Step
from pse_jax import pse as P
from pse_jax.errors import ConfigError
from pse_jax.symmetry import Group


class Transition(NamedTuple):
    obs: jax.Array  # [N, d]
    action: jax.Array  # [N] int (discrete) or [N, d_act]
    reward: jax.Array  # [N]
    terminated: jax.Array  # [] the episode ended for good
    done: jax.Array  # [] terminated or truncated at the time limit
    start: jax.Array  # [] obs is the first of an episode
    next_obs: jax.Array  # [N, d] before any reset
    gstate: jax.Array  # [d_s]
    next_gstate: jax.Array  # [d_s] before any reset
    element: jax.Array  # [] int32: the group element that made this copy (0: the real transition)


def transitions(steps: Step) -> Transition:
    """The replay record of a rollout, ``[T, E, ...]``."""
    return Transition(
        obs=steps.obs,
        action=steps.action,
        reward=steps.reward,
        terminated=steps.terminated,
        done=steps.done,
        start=steps.start,
        next_obs=steps.next_obs,
        gstate=steps.gstate,
        next_gstate=steps.next_gstate,
        element=jnp.zeros(steps.done.shape, jnp.int32),
    )


# how PSE moves a replay record (``pse.augment``)
TRANSITION_ROLES = {
    "obs": P.OBS,
    "next_obs": P.OBS,
    "gstate": P.STATE,
    "next_gstate": P.STATE,
    "action": P.ACTION,
    "element": P.ELEMENT,
}


def augment(group: Group, tr: Transition) -> Transition:
    """``[G, ...]``: the record moved by every group element (actions by ``K_g``)."""
    return P.augment(group, tr, TRANSITION_ROLES)


def example(env, discrete: bool) -> Transition:
    """One zero transition of ``env`` (the buffer's item layout)."""
    n = env.n_agents
    action = (
        jnp.zeros((n,), jnp.int32)
        if discrete
        else jnp.zeros((n,) + env.action_space.shape, jnp.float32)
    )
    return Transition(
        obs=jnp.zeros((n, env.obs_dim)),
        action=action,
        reward=jnp.zeros((n,)),
        terminated=jnp.zeros((), bool),
        done=jnp.zeros((), bool),
        start=jnp.zeros((), bool),
        next_obs=jnp.zeros((n, env.obs_dim)),
        gstate=jnp.zeros((env.state_dim,)),
        next_gstate=jnp.zeros((env.state_dim,)),
        element=jnp.zeros((), jnp.int32),
    )


def make_buffer(capacity: int, rows: int, batch_size: int, seq_len: int):
    """A flashbax trajectory buffer of ``capacity`` transitions in ``rows`` streams.

    Sampling draws ``batch_size`` sequences of ``seq_len`` consecutive steps (any start: period 1).
    """
    length = capacity // rows
    if length < seq_len + 1:
        raise ConfigError(
            f"buffer_size {capacity} over {rows} streams leaves {length} steps per stream, fewer "
            f"than a sampled sequence needs ({seq_len + 1}): raise buffer_size"
        )
    return fbx.make_trajectory_buffer(
        add_batch_size=rows,
        sample_batch_size=batch_size,
        sample_sequence_length=seq_len,
        period=1,
        min_length_time_axis=seq_len,
        max_length_time_axis=length,
    )


def add_rollout(buffer, buffer_state, tr: Transition, group: Group | None):
    """Add a time-major rollout ``[T, E, ...]`` (and its transformed copies when ``group``)."""
    if group is None:
        rows = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), tr)
    else:  # [G, T, E, ...] -> [G*E, T, ...]: element-major rows
        rows = jax.tree_util.tree_map(
            lambda x: jnp.swapaxes(x, 1, 2).reshape(
                (x.shape[0] * x.shape[2], x.shape[1]) + x.shape[3:]
            ),
            augment(group, tr),
        )
    return buffer.add(buffer_state, rows)


def buffer_bytes(buffer_state) -> int:
    """Bytes a buffer state holds (``jax.ShapeDtypeStruct`` leaves work too)."""
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(buffer_state)))
