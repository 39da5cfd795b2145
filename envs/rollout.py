"""The one rollout: ``T`` steps of ``E`` auto-resetting envs under a policy. The learners, the
random-policy baseline, quantify's state sampler and the renderer all call it.

A policy is a pure function ``policy(carry, key, obs[E, N, d], starts[E]) -> (carry, actions,
extra)``: ``carry`` is whatever it threads through time (a GRU state, nothing), ``extra`` any
per-step pytree it wants back (behaviour log-probs, epsilon). The rollout returns the time-major
``Step`` record; values, targets and replay records are computed from it afterwards, in one
batched call instead of once per step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import AutoReset


@struct.dataclass
class EnvCarry:
    """The envs between rollouts: their states, current observations, episode-start flags."""

    state: Any  # AutoResetState batched over envs
    obs: jax.Array  # [E, N, d_obs]
    starts: jax.Array  # [E] true where obs is the first of an episode


class Step(NamedTuple):
    obs: jax.Array  # [E, N, d] observation acted on
    gstate: jax.Array  # [E, d_s] global state acted in
    action: jax.Array  # [E, N] (discrete) or [E, N, d_act]
    reward: jax.Array  # [E, N]
    terminated: jax.Array  # [E]
    done: jax.Array  # [E] terminated or truncated (the env was reset after this step)
    start: jax.Array  # [E] obs is the first of an episode
    next_obs: jax.Array  # [E, N, d] observation reached, before any reset
    next_gstate: jax.Array  # [E, d_s] global state reached, before any reset
    extra: Any  # what the policy returned beside the actions
    info: Any  # {"done", "episode"} for episode_metrics
    env_state: Any  # the env states acted in (keep_states=True), else None
    next_env_state: Any  # the env states reached, before any reset (keep_states=True), else None


def reset_envs(wrapped: AutoReset, key: jax.Array, env_params, num_envs: int) -> EnvCarry:
    obs, state = jax.vmap(wrapped.reset, in_axes=(0, None))(
        jax.random.split(key, num_envs), env_params
    )
    return EnvCarry(state=state, obs=obs, starts=jax.numpy.ones((num_envs,), bool))


def rollout(
    wrapped: AutoReset,
    env_params,
    policy: Callable,
    envs: EnvCarry,
    carry: Any,
    key: jax.Array,
    num_steps: int,
    keep_states: bool = False,
):
    """``num_steps`` steps from ``envs``: ``(envs, carry, key, Step[T, E, ...])``."""
    num_envs = envs.starts.shape[0]

    def body(c, _):
        envs, carry, key = c
        key, k_act, k_step, k_reset = jax.random.split(key, 4)
        gstate = jax.vmap(wrapped.global_state)(envs.state)
        carry, action, extra = policy(carry, k_act, envs.obs, envs.starts)
        obs, state, reward, terminated, _, info = wrapped.step_envs(
            jax.random.split(k_step, num_envs), envs.state, action, env_params, k_reset
        )
        step = Step(
            obs=envs.obs,
            gstate=gstate,
            action=action,
            reward=reward,
            terminated=terminated,
            done=info["done"],
            start=envs.starts,
            next_obs=info["final_obs"],
            next_gstate=jax.vmap(wrapped.env.global_state)(info["final_state"]),
            extra=extra,
            info={"done": info["done"], "episode": info["episode"]},
            env_state=envs.state.env_state if keep_states else None,
            next_env_state=info["final_state"] if keep_states else None,
        )
        return (EnvCarry(state=state, obs=obs, starts=info["done"]), carry, key), step

    (envs, carry, key), steps = jax.lax.scan(body, (envs, carry, key), None, num_steps)
    return envs, carry, key, steps


def random_policy(space, num_envs: int, n_agents: int) -> Callable:
    """The uniformly random policy over ``space`` as a rollout policy (no carry, no extra)."""

    def policy(carry, key, obs, starts):
        return carry, space.sample(key, (num_envs, n_agents)), None

    return policy


def episode_metrics(info, metric_names) -> dict:
    """Means over the episodes that finished in a rollout (``nan`` when none did).

    ``info["done"] [T, E]`` and ``info["episode"]`` (``EpisodeStats`` of ``AutoReset``).
    """
    done = info["done"].astype(jnp.float32)
    count = done.sum()
    ep = info["episode"]

    def mean(x):
        return jnp.where(count > 0, (x * done).sum() / jnp.maximum(count, 1.0), jnp.nan)

    out = {
        "episode_return": mean(ep.episode_return),
        "episode_length": mean(ep.episode_length.astype(jnp.float32)),
        "episodes": count,
    }
    for k in metric_names:
        out[k] = mean(ep.metrics[k])
    return out


def random_policy_metrics(
    env, env_params, key, num_envs: int | None = None, num_steps: int | None = None
):
    """Episode metrics of the uniformly random policy (discrete or box actions): the yardstick
    every summary reports; by default ``env.random_baseline_envs`` envs for
    ``4 * max_steps`` steps."""
    wrapped = AutoReset(env)
    num_envs = num_envs or env.random_baseline_envs
    k_reset, key = jax.random.split(key)
    envs = reset_envs(wrapped, k_reset, env_params, num_envs)
    policy = random_policy(env.action_space, num_envs, env.n_agents)
    *_, steps = rollout(
        wrapped, env_params, policy, envs, None, key, num_steps or 4 * env.max_steps
    )
    return episode_metrics(steps.info, env.metric_names)


def sample_states(env, params, key, num: int, horizon: int | None = None):
    """``num`` env states visited by the uniformly random policy (a random time of each rollout)."""
    wrapped = AutoReset(env)
    horizon = horizon or env.max_steps
    k_reset, k_roll, k_pick = jax.random.split(key, 3)
    envs = reset_envs(wrapped, k_reset, params, num)
    policy = random_policy(env.action_space, num, env.n_agents)
    # the states after steps 1..horizon (after any reset): drop the first state acted in
    *_, steps = rollout(wrapped, params, policy, envs, None, k_roll, horizon + 1, keep_states=True)
    states = jax.tree_util.tree_map(lambda x: x[1:], steps.env_state)  # [T, num, ...]
    pick = jax.random.randint(k_pick, (num,), 0, horizon)
    return jax.tree_util.tree_map(lambda x: x[pick, jnp.arange(num)], states)
