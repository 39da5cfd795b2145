"""Augmentation, consistency losses and weight schedules of ``pse_jax.pse``."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs.wildlife import WildlifeMonitoring
from pse_jax import pse
from pse_jax.pse import (
    PSEConfig,
    augment_discrete_actions,
    augment_logits,
    augment_obs,
    augment_state,
    broadcast_group,
    consistency_weight,
    policy_consistency,
    q_consistency,
    value_consistency,
)


@pytest.fixture(scope="module")
def env():
    return WildlifeMonitoring()


@pytest.fixture(scope="module")
def G(env):
    return env.group("c4")


@pytest.fixture(scope="module")
def obs_batch(env):
    """Observations ``[B, N, d]`` of random reset states (B = 16)."""
    keys = jax.random.split(jax.random.PRNGKey(0), 16)
    obs, states = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, env.default_params())
    return obs, states


# ----------------------------------------------------------------------------------------------
# Augmentation
# ----------------------------------------------------------------------------------------------


def test_augment_moves_each_field_by_its_role(env, G, obs_batch):
    """``pse.augment``: observations by ``L_g``, states by the state matrices, actions by
    ``K_g``, the element index filled in, ``keep`` fields untouched, the rest repeated."""
    from typing import NamedTuple

    class Batch(NamedTuple):
        obs: jax.Array
        gstate: jax.Array
        action: jax.Array
        element: jax.Array
        reward: jax.Array
        extra: jax.Array

    obs, states = obs_batch
    B = obs.shape[0]
    batch = Batch(
        obs=obs,
        gstate=jax.vmap(env.global_state)(states),
        action=jnp.arange(B * env.n_agents).reshape(B, -1) % 5,
        element=jnp.zeros((B,), jnp.int32),
        reward=jnp.linspace(0, 1, B),
        extra=jnp.ones((3, B)),
    )
    roles = {
        "obs": pse.OBS,
        "gstate": pse.STATE,
        "action": pse.ACTION,
        "element": pse.ELEMENT,
        "extra": pse.KEEP,
    }
    aug = pse.augment(G, batch, roles)
    for g in range(G.size):
        np.testing.assert_allclose(aug.obs[g], obs @ np.asarray(G.obs[g]).T, atol=1e-6)
        np.testing.assert_allclose(
            aug.gstate[g], batch.gstate @ np.asarray(G.state[g]).T, atol=1e-6
        )
        np.testing.assert_array_equal(
            aug.action[g], np.asarray(G.action_perm[g])[np.asarray(batch.action)]
        )
        np.testing.assert_array_equal(aug.element[g], np.full((B,), g))
        np.testing.assert_array_equal(aug.reward[g], batch.reward)
    assert aug.extra.shape == (3, B) and aug.element.dtype == jnp.int32
    none = pse.augment(None, batch, roles)
    assert none.obs.shape == (1,) + obs.shape and none.extra.shape == (3, B)
    np.testing.assert_array_equal(none.element[0], batch.element)


def test_augment_obs_matches_loop(env, G, obs_batch):
    obs, _ = obs_batch
    B, N, d = obs.shape
    aug = augment_obs(G, obs)
    chex.assert_shape(aug, (G.size, B, N, d))
    for g in range(G.size):
        for b in range(B):
            for i in range(N):
                np.testing.assert_allclose(aug[g, b, i], G.obs[g] @ obs[b, i], atol=1e-6)
    np.testing.assert_array_equal(aug[0], obs)  # the identity leaves it alone
    assert not np.allclose(aug[1], obs)


def test_augment_obs_equals_observation_of_transformed_state(env, G, obs_batch):
    obs, states = obs_batch
    aug = augment_obs(G, obs)
    observe_moved = jax.jit(  # one compile for every element
        lambda g: jax.vmap(lambda s: env.observe(env.transform_state(s, G, g)))(states)
    )
    for g in range(G.size):
        np.testing.assert_allclose(aug[g], observe_moved(g), atol=1e-6)


def test_augment_state_matches_loop(env, G, obs_batch):
    _, states = obs_batch
    gs = jax.vmap(env.global_state)(states)
    aug = augment_state(G, gs)
    chex.assert_shape(aug, (G.size, gs.shape[0], env.state_dim))
    for g in range(G.size):
        np.testing.assert_allclose(aug[g], gs @ G.state[g].T, atol=1e-6)


def test_transform_gathers_signed_permutations_exactly_and_falls_back_to_matrices(G):
    x = jax.random.normal(jax.random.PRNGKey(0), (6, 2, G.obs.shape[-1]))
    dense = jnp.einsum("gij,...j->g...i", G.obs, x)
    source, sign = pse.signed_permutation(G.obs)  # grid rotations: one +-1 per row
    chex.assert_shape([source, sign], (G.size, G.obs.shape[-1]))
    np.testing.assert_array_equal(pse.transform(G.obs, x), dense)
    # a 45-degree rotation is no permutation, and traced matrices cannot be inspected: einsum
    c = np.cos(np.pi / 4)
    rot = jnp.asarray([[[1.0, 0.0], [0.0, 1.0]], [[c, -c], [c, c]]])
    assert pse.signed_permutation(rot) is None
    v = jax.random.normal(jax.random.PRNGKey(1), (5, 2))
    np.testing.assert_allclose(
        pse.transform(rot, v), jnp.einsum("gij,...j->g...i", rot, v), rtol=1e-6
    )
    np.testing.assert_allclose(jax.jit(pse.transform)(G.obs, x), dense, atol=1e-6)


def test_augment_discrete_actions(G):
    actions = jnp.array([[0, 1, 2], [3, 4, 1]])
    aug = augment_discrete_actions(G, actions)
    chex.assert_shape(aug, (G.size, 2, 3))
    perm = np.asarray(G.action_perm)
    for g in range(G.size):
        np.testing.assert_array_equal(aug[g], perm[g][np.asarray(actions)])
    # r90 by hand: stay->stay, up->left, right->up, down->right, left->down
    np.testing.assert_array_equal(perm[1], [0, 4, 1, 2, 3])
    np.testing.assert_array_equal(aug[1], [[0, 4, 1], [2, 3, 4]])


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), batch=st.integers(1, 4))
def test_augment_logits_consistent_with_action_perm(G, seed, batch):
    logits = jax.random.normal(jax.random.PRNGKey(seed), (batch, 3, 5))
    aug = np.asarray(augment_logits(G, logits))
    chex.assert_shape(aug, (G.size, batch, 3, 5))
    perm = np.asarray(G.action_perm)
    for g in range(G.size):
        for a in range(5):
            # (K_g pi)(K_g a) = pi(a)
            np.testing.assert_allclose(aug[g][..., perm[g][a]], logits[..., a], atol=1e-6)


def test_broadcast_group():
    x = jnp.arange(6.0).reshape(2, 3)
    out = broadcast_group(4, x)
    chex.assert_shape(out, (4, 2, 3))
    np.testing.assert_array_equal(out[3], x)


# ----------------------------------------------------------------------------------------------
# Consistency losses
# ----------------------------------------------------------------------------------------------


def _random_linear(key, d_in, d_out):
    kw, kb = jax.random.split(key)
    return jax.random.normal(kw, (d_out, d_in)), jax.random.normal(kb, (d_out,))


def _policies(G, key, d_obs):
    """A raw linear policy f and its group average ``pi_eq(o) = mean_g K_g^T f(L_g o)``."""
    w, b = _random_linear(key, d_obs, 5)

    def f(o):
        return o @ w.T + b

    def pi_eq(o):
        lo = augment_obs(G, o)  # [G, ..., d]
        fl = f(lo)  # [G, ..., 5]
        return jnp.einsum("gji,g...j->...i", G.action, fl) / G.size  # K_g^{-1} = K_g^T

    return f, pi_eq


@pytest.mark.parametrize("seed", [0, 1])
def test_policy_consistency_zero_for_equivariant_policy(G, obs_batch, seed):
    obs, _ = obs_batch
    f, pi_eq = _policies(G, jax.random.PRNGKey(seed), obs.shape[-1])
    aug = augment_obs(G, obs)
    # the averaged policy is equivariant: pi_eq(L_g o) == K_g pi_eq(o)
    np.testing.assert_allclose(pi_eq(aug), augment_logits(G, pi_eq(obs)), atol=1e-4)
    loss_eq = policy_consistency(G, pi_eq(obs), pi_eq(aug))
    chex.assert_shape(loss_eq, ())
    assert float(loss_eq) == pytest.approx(0.0, abs=1e-6)
    loss_raw = policy_consistency(G, f(obs), f(aug))
    assert float(loss_raw) > 0.1
    # an invariant policy (same logits whatever the obs) is not equivariant either, unless uniform
    const = jnp.broadcast_to(jnp.array([0.0, 2.0, 0.0, 0.0, 0.0]), obs.shape[:-1] + (5,))
    assert float(policy_consistency(G, const, broadcast_group(G.size, const))) > 0.1
    uniform = jnp.zeros(obs.shape[:-1] + (5,))
    assert float(policy_consistency(G, uniform, broadcast_group(G.size, uniform))) == pytest.approx(
        0.0, abs=1e-7
    )


def test_policy_consistency_is_kl_of_transformed_policy(G):
    # one observation's logits; the transformed-obs logits m_g: the loss is
    # mean_g KL(K_g logits || m_g)
    logits = jnp.array([1.0, 0.0, -1.0, 0.5, 2.0])
    m = jax.random.normal(jax.random.PRNGKey(3), (G.size, 5))
    perm = np.asarray(G.action_perm)
    expected = 0.0
    for g in range(G.size):
        p = np.zeros(5)
        # (K_g pi)(K_g a) = pi(a)
        p[perm[g]] = np.exp(np.asarray(logits)) / np.exp(np.asarray(logits)).sum()
        q = np.exp(np.asarray(m[g])) / np.exp(np.asarray(m[g])).sum()
        expected += (p * np.log(p / q)).sum() / G.size
    assert float(policy_consistency(G, logits, m)) == pytest.approx(expected, rel=1e-5)


def test_value_consistency(G, obs_batch):
    obs, _ = obs_batch
    w, b = _random_linear(jax.random.PRNGKey(7), obs.shape[-1], 1)

    def v_raw(o):
        return (o @ w.T + b)[..., 0]

    def v_inv(o):
        return v_raw(augment_obs(G, o)).mean(axis=0)

    aug = augment_obs(G, obs)
    loss = value_consistency(v_inv(obs), v_inv(aug))
    chex.assert_shape(loss, ())
    assert float(loss) == pytest.approx(0.0, abs=1e-6)
    assert float(value_consistency(v_raw(obs), v_raw(aug))) > 0.1
    # hand case: V(s) = [1, 2], V(L_g s) = [[1, 2], [3, 2]] -> ((0 + 0) + (4 + 0)) / 4 = 1
    assert (
        float(value_consistency(jnp.array([1.0, 2.0]), jnp.array([[1.0, 2.0], [3.0, 2.0]]))) == 1.0
    )


def test_q_consistency_hand_case():
    # Q(s, a) for a batch of 2: [1, 2]; Q(L_g s, K_g a) for 2 group elements: [[1, 2], [2, 4]].
    # squared differences: (1-1)^2 = 0, (2-2)^2 = 0, (2-1)^2 = 1, (4-2)^2 = 4 -> mean 5/4 = 1.25
    q = jnp.array([1.0, 2.0])
    qt = jnp.array([[1.0, 2.0], [2.0, 4.0]])
    assert float(q_consistency(q, qt)) == pytest.approx(1.25)
    assert float(q_consistency(q, jnp.stack([q, q, q]))) == 0.0


# ----------------------------------------------------------------------------------------------
# Weight schedule and config
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "schedule,progress,expected",
    [
        ("fixed", 0.0, 1.0),
        ("fixed", 0.5, 1.0),
        ("fixed", 1.0, 1.0),
        # linear from 1.0 to 0.2: 1 + (0.2 - 1) p
        ("linear", 0.0, 1.0),
        ("linear", 0.5, 0.6),
        ("linear", 1.0, 0.2),
        # cosine: 0.2 + 0.5 * 0.8 * (1 + cos(pi p))
        ("cosine", 0.0, 1.0),
        ("cosine", 0.5, 0.6),
        ("cosine", 0.25, 0.2 + 0.4 * (1 + math.sqrt(0.5))),  # 0.88284...
        ("cosine", 1.0, 0.2),
        # progress is clipped to [0, 1]
        ("linear", 2.0, 0.2),
        ("cosine", -1.0, 1.0),
    ],
)
def test_consistency_weight(schedule, progress, expected):
    w = consistency_weight(schedule, 1.0, 0.2, jnp.float32(progress))
    chex.assert_shape(w, ())
    assert float(w) == pytest.approx(expected, abs=1e-6)


def test_consistency_weight_jittable():
    f = jax.jit(lambda p: consistency_weight("cosine", 0.5, 0.0, p))
    assert float(f(jnp.float32(1.0))) == pytest.approx(0.0, abs=1e-7)
    assert float(f(jnp.float32(0.0))) == pytest.approx(0.5)


def test_consistency_weight_unknown_schedule():
    with pytest.raises(
        ValueError, match=r"unknown consistency schedule 'exp': choose one of fixed, linear, cosine"
    ):
        consistency_weight("exp", 1.0, 0.0, jnp.float32(0.5))


def test_pse_config():
    with pytest.raises(ValueError, match=r"unknown pse mode 'full': choose one of none, da, pse"):
        PSEConfig(mode="full")
    with pytest.raises(ValueError, match="unknown consistency schedule"):
        PSEConfig(schedule="step")
    with pytest.raises(ValueError, match="must be >= 0"):
        PSEConfig(weight=-0.1)
    assert PSEConfig(mode="pse").augments and PSEConfig(mode="da").augments
    assert not PSEConfig(mode="none").augments
    assert set(pse.MODES) == {"none", "da", "pse"}


def test_the_default_pse_is_the_measured_adaptive_rule_and_da_ignores_the_weight():
    """The default is the per-element adaptive rule with the sharper trust (results/README.md, "PSE
    variants across noise levels"); none and da have no consistency term, whatever
    ``weight`` holds."""
    default = PSEConfig()
    assert default.mode == "pse" and default.adaptive and default.adaptive_scale == 0.1
    assert not PSEConfig(weight=0.1).adaptive
    trust = jnp.array([1.0, 0.5, 0.01])
    for mode in ("none", "da"):
        cfg = PSEConfig(mode=mode)
        assert not cfg.adaptive
        weight, share = cfg.element_weights(0.5, trust)
        np.testing.assert_array_equal(weight, 0.0)
        np.testing.assert_array_equal(share, 1.0)
    weight, share = default.element_weights(1.0, trust)  # the measured trust, 0 below the floor
    assert default.floor == 0.05 and default.images == 1 and default.replay == "real"
    np.testing.assert_allclose(share, [1.0, 0.5, 0.0])
    np.testing.assert_allclose(weight, default.adaptive_max * np.array([1.0, 0.5, 0.0]))
