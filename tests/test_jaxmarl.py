"""The JaxMARL adapter: shapes, auto-reset, and MAPPO training through it (skipped
without jaxmarl)."""

import importlib.util

import chex
import jax
import numpy as np
import pytest

from envs import core

# found, not imported: collecting this file in every test worker should not cost jaxmarl's import
HAVE_JAXMARL = importlib.util.find_spec("jaxmarl") is not None

needs_jaxmarl = pytest.mark.skipif(
    not HAVE_JAXMARL, reason='jaxmarl not installed (pip install -e ".[bench]")'
)


@pytest.fixture(scope="module")
def env():
    return core.make("jaxmarl", scenario="MPE_simple_spread_v3")


@needs_jaxmarl
def test_adapter_stacks_agents(env):
    params = env.default_params()
    obs, state = env.reset(jax.random.PRNGKey(0), params)
    chex.assert_shape(obs, (3, env.obs_dim))
    chex.assert_shape(env.global_state(state), (env.state_dim,))
    actions = np.array([0, 1, 2])
    obs2, state2, reward, term, trunc, _ = jax.jit(env.step)(
        jax.random.PRNGKey(1), state, actions, params
    )
    chex.assert_shape(obs2, (3, env.obs_dim))
    chex.assert_shape(reward, (3,))
    assert not bool(term) and not bool(trunc)
    # the same step through JaxMARL's own dicts
    ref_obs, _, ref_rew, _, _ = env._inner.step_env(
        jax.random.PRNGKey(1), state.inner, {a: actions[i] for i, a in enumerate(env._agents)}
    )
    np.testing.assert_allclose(obs2[1], ref_obs["agent_1"], rtol=1e-6)
    np.testing.assert_allclose(reward[2], ref_rew["agent_2"], rtol=1e-6)
    assert env.group().size == 1


@needs_jaxmarl
def test_episode_ends_at_the_time_limit_as_truncation(env):
    """After ``max_steps`` (25, the MPE limit) steps exactly: JaxMARL's own ``done``
    comes a step later."""
    assert env.max_steps == 25
    wrapped = core.AutoReset(env)
    params = env.default_params()
    _, state = wrapped.reset(jax.random.PRNGKey(0), params)
    step = jax.jit(wrapped.step)
    truncs = []
    for t in range(env.max_steps + 1):
        _, state, _, term, trunc, info = step(
            jax.random.PRNGKey(t), state, np.zeros(3, np.int32), params
        )
        truncs.append(bool(trunc))
        assert not bool(term)
    assert truncs.index(True) == env.max_steps - 1 and truncs[env.max_steps] is False


@needs_jaxmarl
def test_mappo_trains_through_the_adapter(env):
    from pse_jax.pse import PSEConfig
    from train import make_train
    from train.mappo import MAPPOConfig

    cfg = MAPPOConfig(
        total_steps=200,
        num_envs=4,
        rollout_len=50,
        update_epochs=1,
        num_minibatches=1,
        hidden=(16, 16),
        pse=PSEConfig(mode="none"),
    )
    _, metrics = jax.jit(make_train(cfg, env))(jax.random.PRNGKey(0))
    assert np.isfinite(np.asarray(metrics["pg_loss"])).all()
    assert np.isfinite(np.asarray(metrics["episode_return"])).any()


def test_missing_package_error_names_the_extra(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake(name, *a, **k):
        if name == "jaxmarl":
            raise ImportError("no jaxmarl")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(ValueError, match=r"\.\[bench\]"):
        core.make("jaxmarl")
