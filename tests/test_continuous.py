"""Continuous actions: MPE velocities and their group, the Gaussian policy, MAPPO / MADDPG on
continuous actions, QMIX through the 0.2 action grid (``Discretised``)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.stats import norm
from xla_options import RUNTIME_HEAVY

from envs import core
from envs.discretised import Discretised, action_grid
from envs.rollout import random_policy_metrics
from pse_jax import pse as P
from pse_jax.pse import PSEConfig
from pse_jax.symmetry import GroupError
from train import make_train
from train.maddpg import MADDPGConfig
from train.maddpg import make_learner as maddpg_learner
from train.mappo import MAPPOConfig
from train.mappo import make_learner as mappo_learner
from train.policies import distribution
from train.qmix import QMIXConfig
from train.qmix import make_learner as qmix_learner


@pytest.fixture(scope="module")
def env():
    return core.make("cooperative_navigation", actions="continuous")


def test_continuous_navigation_is_equivariant_at_noise_zero(env):
    group = env.group()
    assert group.size == 8 and not group.discrete
    params = env.default_params()
    k_reset, k_a, k_step = jax.random.split(jax.random.PRNGKey(0), 3)
    _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, 16), params)
    actions = jax.random.uniform(
        k_a, (16, env.n_agents, 2), minval=-1.5, maxval=1.5
    )  # some clipped
    keys = jax.random.split(k_step, 16)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    obs, s1, r, *_ = step(keys, state, actions, params)
    for g in range(group.size):
        moved = jax.vmap(lambda s: env.transform_state(s, group, g))(state)
        obs_g, s1_g, r_g, *_ = step(keys, moved, actions @ group.action[g].T, params)
        np.testing.assert_allclose(obs_g, obs @ group.obs[g].T, atol=1e-4)
        np.testing.assert_allclose(r_g, r, atol=1e-4)
        np.testing.assert_allclose(
            jax.vmap(env.global_state)(s1_g),
            jax.vmap(env.global_state)(s1) @ group.state[g].T,
            atol=1e-4,
        )


def test_bad_action_kind_is_refused():
    with pytest.raises(ValueError, match="discrete or continuous"):
        core.make("cooperative_navigation", actions="analog")


def test_gaussian_log_prob_entropy_and_consistency(env):
    dist = distribution(env.action_space)
    assert not dist.discrete and dist.size == 2
    mean = jnp.array([[0.3, -0.2], [1.0, 0.5]])
    log_std = jnp.array([-0.5, 0.2])
    a = jnp.array([[0.1, 0.0], [0.7, 1.4]])
    expect = norm.logpdf(a, mean, jnp.exp(log_std)).sum(-1)
    np.testing.assert_allclose(dist.log_prob(mean, log_std, a), expect, rtol=1e-5)
    np.testing.assert_allclose(
        dist.entropy(mean, log_std),
        np.sum(0.5 * np.log(2 * np.pi * np.e) + np.asarray(log_std)),
        rtol=1e-5,
    )
    np.testing.assert_allclose(dist.env_action(jnp.array([2.0, -3.0, 0.5])), [1.0, -1.0, 0.5])
    group = env.group()
    equivariant = P.transform(group.action, mean)  # mu(L_g o) = K_g mu(o)
    assert float(dist.consistency(group, mean, equivariant, jnp.zeros(2))) < 1e-10
    assert (
        float(
            dist.consistency(group, mean, jnp.broadcast_to(mean, equivariant.shape), jnp.zeros(2))
        )
        > 0.1
    )
    # a log-std that differs between the two axes is not symmetric under the quarter turns
    assert float(dist.consistency(group, mean, equivariant, log_std)) > 0.1


def test_equivariant_gaussian_policy_scores_exactly_zero(env):
    """A linear policy made equivariant by group averaging, ``mu(o) = A o`` with
    ``A = mean_g K_g^T A0 L_g``, and an isotropic log-std: a standard deviation moves only by the
    permutation part ``|K_g|`` (a signed ``K_g`` would turn the isotropic -0.5 into +0.5 on one
    axis under a quarter turn and pull it towards 0)."""
    group, dist = env.group(), distribution(env.action_space)
    a0 = jax.random.normal(jax.random.PRNGKey(1), (2, env.obs_dim))
    a_eq = jnp.mean(jnp.einsum("gji,jk,gkl->gil", group.action, a0, group.obs), axis=0)
    obs = jax.random.normal(jax.random.PRNGKey(2), (16, env.n_agents, env.obs_dim)) * 10
    mu = lambda o: o @ a_eq.T  # noqa: E731
    out, out_g = mu(obs), mu(P.augment_obs(group, obs))
    np.testing.assert_allclose(
        out_g, P.transform(group.action, out), atol=1e-4
    )  # it is equivariant
    iso = jnp.full((2,), -0.5)
    assert float(dist.consistency(group, out, out_g, iso)) < 1e-9
    # the signed matrices would have scored it: r90 maps (-0.5, -0.5) to (0.5, -0.5)
    signed_gap = jnp.square(P.transform(group.action, iso) - iso).sum(-1).mean()
    assert float(signed_gap) > 0.4
    # per-element weights of zero silence the term; the non-equivariant mean still counts elsewhere
    raw = jnp.broadcast_to(out, out_g.shape)
    w = jnp.zeros(group.size).at[1].set(1.0)
    np.testing.assert_allclose(
        float(dist.consistency(group, out, raw, iso, w)),
        float(P.action_consistency(group, out, raw, w)),
        rtol=1e-6,
    )
    assert float(dist.consistency(group, out, raw, iso, jnp.zeros(group.size))) == 0.0


@pytest.mark.parametrize("mode", [pytest.param("none", marks=pytest.mark.slow), "pse"])
def test_mappo_gaussian_update_runs(env, mode):
    cfg = MAPPOConfig(
        total_steps=80,
        num_envs=4,
        rollout_len=20,
        hidden=(32, 32),
        pse=PSEConfig(mode=mode, weight=0.1),
    )
    learner = mappo_learner(cfg, env)
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))
    chex.assert_shape(state.train.params["log_std"], (2,))
    state, m = jax.jit(learner.update)(state)
    assert np.isfinite(m["pg_loss"]) and np.isfinite(m["entropy"])
    assert (m["consistency"] > 0) == (mode == "pse")


# ~50 s; the default run's learning checks are PSE-MAPPO's and the off-policy ones
@pytest.mark.slow
def test_mappo_gaussian_learns_on_a_tiny_budget(env):
    cfg = MAPPOConfig(
        total_steps=40_000, num_envs=16, rollout_len=25, pse=PSEConfig(mode="pse", weight=0.1)
    )
    _, m = jax.jit(make_train(cfg, env), compiler_options=RUNTIME_HEAVY)(jax.random.PRNGKey(0))
    rand = jax.jit(lambda k: random_policy_metrics(env, env.default_params(), k))(
        jax.random.PRNGKey(3)
    )
    got = float(np.nanmean(m["episode_return"][-5:]))
    assert got > float(rand["episode_return"]) + 10.0, (got, rand["episode_return"])


def test_maddpg_continuous_update_runs(env):
    cfg = MADDPGConfig(
        total_steps=60,
        num_envs=2,
        rollout_len=10,
        batch_size=16,
        grad_steps=1,
        learning_starts=10,
        buffer_size=400,
        hidden=(16, 16),
        pse=PSEConfig(mode="pse", weight=0.1),
    )
    learner = maddpg_learner(cfg, env)
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))
    assert state.buffer.experience.action.dtype == jnp.float32
    update = jax.jit(learner.update)
    state, _ = update(state)
    state, m = update(state)
    assert np.isfinite(m["critic_loss"]) and m["consistency"] > 0
    actions = np.asarray(state.buffer.experience.action[:, :10])
    assert np.all(np.abs(actions) <= 1.0) and actions.std() > 0.01


def test_discretised_grid_and_group(env):
    d = Discretised(env, 0.2)
    assert d.action_space.n == 121
    np.testing.assert_allclose(
        np.unique(d.grid[:, 0]), np.round(np.arange(-1, 1.01, 0.2), 6), atol=1e-6
    )
    group = d.group()
    assert group.discrete and group.action.shape == (8, 121, 121)
    perm = np.asarray(group.action_perm)
    for g in range(group.size):  # a permutation that moves grid actions like K_g moves vectors
        assert sorted(perm[g]) == list(range(121))
        np.testing.assert_allclose(
            d.grid[perm[g]], d.grid @ np.asarray(env.group().action[g]).T, atol=1e-6
        )
    table = np.asarray(group.table)
    for g in range(group.size):
        for h in range(group.size):
            np.testing.assert_array_equal(perm[g][perm[h]], perm[table[g, h]])
    with pytest.raises(ValueError, match="evenly"):
        action_grid(env.action_space, 0.3)
    with pytest.raises(ValueError, match="Box"):
        Discretised(core.make("wildlife"))


def test_discretised_rejects_a_group_that_leaves_the_grid(env):
    from envs.discretised import grid_permutations

    rot45 = np.array(
        [[np.cos(np.pi / 4), -np.sin(np.pi / 4)], [np.sin(np.pi / 4), np.cos(np.pi / 4)]]
    )
    with pytest.raises(GroupError, match="off the grid"):
        grid_permutations(action_grid(env.action_space, 0.2), np.stack([np.eye(2), rot45]))


# the action grid and its group are checked in the default suite (test_discretised_grid_and_group)
@pytest.mark.slow
def test_qmix_runs_continuous_tasks_on_the_action_grid(env):
    cfg = QMIXConfig(
        total_steps=40,
        num_envs=2,
        rollout_len=10,
        batch_size=4,
        seq_len=10,
        burn_in=2,
        grad_steps=1,
        learning_starts=10,
        buffer_size=400,
        hidden=(16,),
        gru_features=16,
        mixer_embed=8,
        pse=PSEConfig(mode="pse", weight=0.1),
    )
    learner = qmix_learner(cfg, env)
    assert isinstance(learner.env, Discretised) and learner.env.action_space.n == 121
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))
    update = jax.jit(learner.update)
    state, _ = update(state)
    state, m = update(state)
    assert np.isfinite(m["td_loss"]) and m["consistency"] > 0
    assert int(state.buffer.experience.action.max()) < 121
