"""The contract every registered env keeps (``envs.core.available()``): jitted reset and step,
shapes that match ``obs_dim`` / ``state_dim`` / ``n_agents``, a time limit at ``max_steps``, no
NaN over a random rollout, and, at zero noise, observations and global states that move with
the state: ``observe(g s) = L_g observe(s)`` and ``global_state(g s) = S_g global_state(s)``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import core
from envs.core import AutoReset, Box, Discrete
from envs.rollout import random_policy, reset_envs, rollout

# MJX: a minute of compile for the rollout; JaxMARL's adapter: tests/test_jaxmarl.py
SLOW = {"formation", "jaxmarl"}
VARIANTS = {
    "wildlife-egocentric": ("wildlife", {"obs": "egocentric"})
}  # other observations of an env
ENVS = [
    pytest.param((n, {}), id=n, marks=pytest.mark.slow)
    if n in SLOW
    else pytest.param((n, {}), id=n)
    for n in core.available()
] + [pytest.param(v, id=k) for k, v in VARIANTS.items()]
NUM_ENVS = 2


@pytest.fixture(scope="module", params=ENVS)
def trace(request):
    """A random-policy rollout one step past the time limit, with the states it visited."""
    name, options = request.param
    env = core.make(name, **options)
    params = env.default_params()
    wrapped = AutoReset(env)
    policy = random_policy(env.action_space, NUM_ENVS, env.n_agents)

    @jax.jit
    def run(key):
        k_reset, k_roll = jax.random.split(key)
        envs = reset_envs(wrapped, k_reset, params, NUM_ENVS)
        return rollout(
            wrapped, params, policy, envs, None, k_roll, env.max_steps + 1, keep_states=True
        )[-1]

    return env, params, run(jax.random.PRNGKey(0))


def test_reset_and_step_jit_with_declared_shapes(trace):
    env, params, _ = trace
    obs, state = jax.jit(env.reset)(jax.random.PRNGKey(1), params)
    assert obs.shape == (env.n_agents, env.obs_dim)
    assert env.global_state(state).shape == (env.state_dim,)
    actions = env.action_space.sample(jax.random.PRNGKey(2), (env.n_agents,))
    obs2, _, reward, terminated, truncated, info = jax.jit(env.step)(
        jax.random.PRNGKey(3), state, actions, params
    )
    assert obs2.shape == obs.shape and reward.shape == (env.n_agents,)
    assert terminated.shape == () and truncated.shape == () and terminated.dtype == jnp.bool_
    assert set(info["metrics"]) == set(env.metric_names)
    assert env.task_metric == "" or env.task_metric in env.metric_names
    assert isinstance(env.action_space, (Discrete, Box))


def test_random_rollout_is_finite_and_hits_the_time_limit(trace):
    env, _, steps = trace
    T = env.max_steps + 1
    assert steps.obs.shape == (T, NUM_ENVS, env.n_agents, env.obs_dim)
    assert steps.gstate.shape == (T, NUM_ENVS, env.state_dim)
    for name, x in (
        ("obs", steps.obs),
        ("gstate", steps.gstate),
        ("reward", steps.reward),
        ("next_obs", steps.next_obs),
    ):
        assert np.isfinite(np.asarray(x)).all(), f"{name} has NaN or inf"
    # every env's first episode ended by step max_steps
    assert np.asarray(steps.done[: env.max_steps]).any(axis=0).all()


def test_observations_move_with_the_state_at_zero_noise(trace):
    env, _, steps = trace
    group = env.group()
    T = steps.done.shape[0]
    pick = jax.tree_util.tree_map(
        lambda x: x[jnp.array([0, T // 2, T - 1])].reshape((-1,) + x.shape[2:]), steps.env_state
    )

    @jax.jit
    def moved(g):
        sg = jax.vmap(lambda s: env.transform_state(s, group, g))(pick)
        return jax.vmap(env.observe)(sg), jax.vmap(env.global_state)(sg)

    obs, gstate = jax.jit(lambda p: (jax.vmap(env.observe)(p), jax.vmap(env.global_state)(p)))(pick)
    for g in range(group.size):
        obs_g, gstate_g = moved(g)
        np.testing.assert_allclose(
            obs_g, obs @ np.asarray(group.obs[g]).T, atol=1e-5, err_msg=f"obs, element {g}"
        )
        np.testing.assert_allclose(
            gstate_g,
            gstate @ np.asarray(group.state[g]).T,
            atol=1e-5,
            err_msg=f"state, element {g}",
        )
