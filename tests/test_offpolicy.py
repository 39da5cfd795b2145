"""QMIX and MADDPG: mixer monotonicity, target updates, TD targets, Gumbel straight-through,
replay with vmapped seeds and PSE copies, the Q consistency term, and learning on tiny budgets."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs import core
from envs.rollout import random_policy_metrics
from pse_jax import pse as P
from pse_jax.nets import MonotonicMixer
from pse_jax.pse import PSEConfig
from train import make_train, replay
from train.common import gumbel_softmax
from train.maddpg import MADDPGConfig
from train.maddpg import make_algorithm as maddpg_algorithm
from train.maddpg import make_learner as maddpg_learner
from train.offpolicy import OffPolicyConfig, episode_end, sample_weights, target_update
from train.qmix import QMIXConfig, td_targets
from train.qmix import make_algorithm as qmix_algorithm
from train.qmix import make_learner as qmix_learner


@pytest.fixture(scope="module")
def wildlife():
    return core.make("wildlife")


@pytest.fixture(scope="module")
def navigation():
    return core.make("cooperative_navigation")


# ----------------------------------------------------------------------------------------------
# Pieces
# ----------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnums=1)  # one program per agent count, not one per eager op
def _mixer_grads(key, n):
    """``dQ_tot / dq [32, n]`` of a random mixer at 32 random ``(q, s)``."""
    k_init, k_q, k_s = jax.random.split(key, 3)
    mixer = MonotonicMixer(embed=8, hyper_hidden=16)
    q = 3.0 * jax.random.normal(k_q, (32, n))
    s = 3.0 * jax.random.normal(k_s, (32, 7))
    params = mixer.init(k_init, q[0], s[0])
    return jax.vmap(jax.grad(lambda q, s: mixer.apply(params, q, s)))(q, s)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 5))
def test_mixer_is_monotonic_in_every_agent_q(seed, n):
    grads = _mixer_grads(jax.random.PRNGKey(seed), n)
    chex.assert_shape(grads, (32, n))
    assert np.all(np.asarray(grads) >= 0.0)
    assert np.any(np.asarray(grads) > 0.0)


def test_polyak_and_hard_target_updates():
    params, target = {"w": jnp.full((3,), 2.0)}, {"w": jnp.zeros((3,))}
    soft = target_update(OffPolicyConfig(tau=0.25), params, target, jnp.asarray(7))
    np.testing.assert_allclose(soft["w"], 0.5)  # (1 - tau) * 0 + tau * 2
    hard = OffPolicyConfig(target_period=4)
    np.testing.assert_allclose(target_update(hard, params, target, jnp.asarray(3))["w"], 0.0)
    np.testing.assert_allclose(target_update(hard, params, target, jnp.asarray(8))["w"], 2.0)


def test_td_targets_hand_computed():
    reward = jnp.array([1.0, -0.5, 0.25])
    end = jnp.array([False, True, False])
    next_q = jnp.array([2.0, 5.0, -1.0])
    np.testing.assert_allclose(td_targets(reward, end, next_q, 0.9), [1.0 + 1.8, -0.5, 0.25 - 0.9])
    # no gradient flows into the target network's value
    g = jax.grad(lambda q: td_targets(reward, end, q, 0.9).sum())(next_q)
    np.testing.assert_array_equal(g, 0.0)


def test_episode_end_bootstraps_at_the_time_limit_unless_told_not_to():
    batch = replay.Transition(*[None] * len(replay.Transition._fields))._replace(
        terminated=jnp.array([True, False, False]), done=jnp.array([True, True, False])
    )
    np.testing.assert_array_equal(episode_end(OffPolicyConfig(), batch), [True, False, False])
    np.testing.assert_array_equal(
        episode_end(OffPolicyConfig(bootstrap_truncated=False), batch), [True, True, False]
    )


def test_gumbel_softmax_is_one_hot_forward_and_soft_backward():
    key = jax.random.PRNGKey(0)
    logits = jnp.array([[0.5, -1.0, 2.0, 0.0], [1.0, 1.0, -2.0, 0.3]])
    hard = gumbel_softmax(key, logits, 0.7, hard=True)
    soft = gumbel_softmax(key, logits, 0.7, hard=False)
    np.testing.assert_allclose(hard.sum(-1), 1.0)
    assert set(np.unique(np.asarray(hard))) <= {0.0, 1.0}
    np.testing.assert_array_equal(np.argmax(hard, -1), np.argmax(soft, -1))
    w = jnp.array([[1.0, -2.0, 3.0, 0.5], [0.0, 1.0, -1.0, 2.0]])
    g_hard = jax.grad(lambda x: jnp.sum(w * gumbel_softmax(key, x, 0.7, hard=True)))(logits)
    g_soft = jax.grad(lambda x: jnp.sum(w * gumbel_softmax(key, x, 0.7, hard=False)))(logits)
    np.testing.assert_allclose(g_hard, g_soft, rtol=1e-5)
    assert np.abs(np.asarray(g_hard)).sum() > 0


def test_q_consistency_is_zero_for_an_equivariant_q_and_positive_otherwise(wildlife):
    group = wildlife.group()
    k_s, k_a = jax.random.split(jax.random.PRNGKey(1))
    s = jax.random.normal(k_s, (16, wildlife.state_dim))
    a = jax.random.randint(k_a, (16, wildlife.n_agents), 0, 5)
    s_g, a_g = P.augment_state(group, s), P.augment_discrete_actions(group, a)

    def invariant_q(s, a):  # L_g is orthogonal and "stay" (action 0) is fixed by every K_g
        return jnp.sum(s**2, -1) + jnp.sum(a == 0, -1)

    def biased_q(s, a):  # prefers one direction and one coordinate
        return s[..., 0] + jnp.sum(a == 1, -1)

    assert float(P.q_consistency(invariant_q(s, a), invariant_q(s_g, a_g))) < 1e-8
    assert float(P.q_consistency(biased_q(s, a), biased_q(s_g, a_g))) > 0.1


# ----------------------------------------------------------------------------------------------
# Replay
# ----------------------------------------------------------------------------------------------


def _steps(env, T, E, key):
    """A real rollout record of ``T`` random steps in ``E`` envs."""
    from envs.core import AutoReset
    from envs.rollout import reset_envs, rollout

    wrapped = AutoReset(env)
    params = env.default_params()

    def policy(carry, k, obs, starts):
        return carry, jax.random.randint(k, obs.shape[:2], 0, env.action_space.n), {}

    @jax.jit  # one compile, instead of one per eager operation of the reset
    def record(key):
        envs = reset_envs(wrapped, key, params, E)
        return rollout(wrapped, params, policy, envs, jnp.zeros(()), key, T)[3]

    return record(key)


def test_buffer_insert_and_sample_with_vmapped_seeds(wildlife):
    T, E, seeds, L = 30, 2, 3, 8
    buffer = replay.make_buffer(capacity=200, rows=E, batch_size=5, seq_len=L)

    def one_seed(key):
        state = buffer.init(replay.example(wildlife, discrete=True))
        tr = replay.transitions(_steps(wildlife, T, E, key))
        state = replay.add_rollout(buffer, state, tr, None)
        return state, buffer.sample(state, key).experience

    state, batch = jax.jit(jax.vmap(one_seed))(jax.random.split(jax.random.PRNGKey(0), seeds))
    chex.assert_shape(batch.obs, (seeds, 5, L, wildlife.n_agents, wildlife.obs_dim))
    chex.assert_shape(batch.gstate, (seeds, 5, L, wildlife.state_dim))
    # sampled steps are consecutive steps of one env: next obs is the following
    # obs (no reset between)
    nxt, follow = np.asarray(batch.next_obs[:, :, :-1]), np.asarray(batch.obs[:, :, 1:])
    same = np.all(np.isclose(nxt, follow), axis=(-1, -2))
    np.testing.assert_array_equal(same, ~np.asarray(batch.start[:, :, 1:]))
    # the seeds' buffers are their own
    assert not np.allclose(state.experience.obs[0], state.experience.obs[1])
    per_seed = jax.tree_util.tree_map(lambda x: x[0], state)
    assert replay.buffer_bytes(per_seed) == replay.buffer_bytes(state) // seeds
    assert replay.buffer_bytes(jax.eval_shape(lambda: per_seed)) == replay.buffer_bytes(per_seed)


def test_qmix_bootstrap_reads_each_final_obs_from_its_own_state():
    """``agent_q``'s ``q_next`` (one pass over the sequence, plus one step at the time-limit ends)
    equals reading every ``next_obs[t]`` one step on from the state after ``obs[t]``, wherever a
    target uses it: with 5-step episodes a 12-step window holds up to 3 time limits (the budget);
    the second window ends in a capture."""
    from pse_jax.nets import RecurrentQ
    from train.qmix import QMIXModel, agent_q

    env = core.make("wildlife", max_steps=5)
    n, A, L, E = env.n_agents, env.action_space.n, 12, 4
    tr = replay.transitions(_steps(env, 30, E, jax.random.PRNGKey(3)))
    qnet = RecurrentQ(A, (16,), 16)
    params = jax.jit(qnet.init)(
        jax.random.PRNGKey(0),
        jnp.zeros((n, 16)),
        jnp.zeros((1, n, env.obs_dim)),
        jnp.zeros((1, n), bool),
    )
    model = QMIXModel(qnet, MonotonicMixer(8), env.group(), n, A, env.max_steps)
    fast = jax.jit(lambda p, b, fresh: agent_q(model, p, b.obs, b.start, b.next_obs, fresh))
    step = lambda h, o: qnet.apply(params, h, o[None], jnp.zeros((1, E * n), bool))[1][0]  # noqa: E731

    @jax.jit
    def reference(b):  # every step's q, and each next_obs read from the hidden state before it
        resets = jnp.broadcast_to(b.start[..., None], (L, E, n)).reshape(L, E * n)
        hs, q_ref = qnet.apply(params, jnp.zeros((E * n, 16)), b.obs.reshape(L, E * n, -1), resets)
        next_ref = jax.vmap(step)(hs, b.next_obs.reshape(L, E * n, -1)).reshape(L, E, n, A)
        return q_ref, next_ref

    for t0, time_limits in ((14, 3), (17, 2)):
        b = jax.tree_util.tree_map(lambda x: x[t0 : t0 + L], tr)  # [L, E, ...] consecutive steps
        fresh = b.done & ~b.terminated
        assert int(fresh[:-1].sum(0).max()) == time_limits and bool(b.terminated.any()) == (
            t0 == 17
        )
        q, q_next = fast(params, b, fresh)
        q_ref, next_ref = reference(b)
        np.testing.assert_allclose(q, q_ref.reshape(L, E, n, A), atol=1e-5)
        used = np.asarray(~b.terminated)  # a terminal step's bootstrap is multiplied by zero
        np.testing.assert_allclose(np.asarray(q_next)[used], np.asarray(next_ref)[used], atol=1e-5)


@pytest.mark.slow  # pse.replay=images with every image, the supplement's setting (not the default)
def test_qmix_consistency_copies_ride_in_the_online_pass():
    """``pse=pse`` (every image, stored in the buffer as the supplement does): the transformed
    copies run in the online network's pass over the sample (one scan of ``(1 + G - 1) B``
    sequences). The loss and its gradients equal the TD loss without the term (``pse=da``) plus the
    consistency of eq. 10 from a separate pass over the copies, and the copies leave the bootstraps
    of the real sequences alone (5-step episodes: time limits inside every 12-step window)."""
    from train.qmix import QMIXModel, agent_q

    env = core.make("wildlife", max_steps=5)
    group, L, E = env.group(), 12, 4
    tr = replay.transitions(_steps(env, 40, E, jax.random.PRNGKey(3)))
    batch = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x[14 : 14 + L], 0, 1), tr)  # [E, L, ...]
    small = dict(SMALL_QMIX, seq_len=L, burn_in=2)
    cfg, cfg_da = (
        QMIXConfig(
            total_steps=60,
            pse=PSEConfig(mode=m, weight=0.5, images="all", replay="images"),
            **small,
        )
        for m in ("pse", "da")
    )
    alg, alg_da = qmix_algorithm(cfg, env), qmix_algorithm(cfg_da, env)
    params = alg.init_params(jax.random.PRNGKey(0))
    target = jax.tree_util.tree_map(lambda x: x * 0.9, params)
    weight = jnp.array([0.0, 0.5, 0.25, 1.0])
    share = jnp.ones(group.size) / group.size
    model = QMIXModel(
        alg_da.loss.keywords["model"].qnet,
        MonotonicMixer(8),
        group,
        env.n_agents,
        env.action_space.n,
        5,
    )
    take = lambda q, a: jnp.take_along_axis(q, a[..., None], axis=-1)[..., 0]  # noqa: E731

    def reference(p):
        td, _ = alg_da.loss(p, target, batch, None, weight, share)
        b = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), batch)
        q, _ = agent_q(model, p["agent"], b.obs, b.start)
        q_tot = model.mixer.apply(p["mixer"], take(q, b.action), b.gstate)

        def gap(obs_g, action_g, state_g):  # of one element's images (vmapped: one compile)
            q_g, _ = agent_q(model, p["agent"], obs_g, b.start)
            q_tot_g = model.mixer.apply(p["mixer"], take(q_g, action_g), state_g)
            return jnp.square(q_tot_g - q_tot)[cfg.burn_in :].mean()

        gaps = jax.vmap(gap)(
            P.augment_obs(group, b.obs)[1:],
            P.augment_discrete_actions(group, b.action)[1:],
            P.augment_state(group, b.gstate)[1:],
        )
        return td + jnp.sum(weight[1:] * gaps) / group.size, td

    fused = jax.jit(
        jax.value_and_grad(lambda p: alg.loss(p, target, batch, None, weight, share), has_aux=True)
    )
    (loss, stats), grads = fused(params)
    (loss_ref, td_ref), grads_ref = jax.jit(jax.value_and_grad(reference, has_aux=True))(params)
    assert float(stats["consistency"]) > 0
    np.testing.assert_allclose(float(stats["td_loss"]), float(td_ref), rtol=1e-5)
    np.testing.assert_allclose(float(loss), float(loss_ref), rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(grads_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def _replay_window(env, L, E=4, start=14):
    """A sample of ``E`` real sequences of ``L`` steps from a random rollout, ``[E, L, ...]``."""
    tr = replay.transitions(_steps(env, 40, E, jax.random.PRNGKey(3)))
    return jax.tree_util.tree_map(lambda x: jnp.swapaxes(x[start : start + L], 0, 1), tr)


# da's images are pse's without the consistency term: -m slow
@pytest.mark.parametrize("mode", [pytest.param("da", marks=pytest.mark.slow), "pse"])
def test_qmix_real_replay_makes_the_images_a_stored_buffer_would_hold(mode):
    """``pse.replay=real`` with every image: the TD loss of real sequences equals the
    ``pse.replay=images`` TD loss of a sample holding every element's stored copy of them — the
    two replays differ in what the buffer keeps, not in what a sample's TD loss is. (The
    consistency terms differ: a stored copy is compared with its own images, every pair of
    elements of the orbit, where a real sequence is compared with each of its images.)"""
    env = core.make("wildlife", max_steps=5)
    group, L = env.group(), 12
    batch = _replay_window(env, L)
    small = dict(SMALL_QMIX, seq_len=L, burn_in=2)
    real, stored = (
        qmix_algorithm(
            QMIXConfig(
                total_steps=60,
                pse=PSEConfig(mode=mode, weight=0.5, images="all", replay=r),
                **small,
            ),
            env,
        )
        for r in ("real", "images")
    )
    params = real.init_params(jax.random.PRNGKey(0))
    target = jax.tree_util.tree_map(lambda x: x * 0.9, params)
    share, weight = jnp.ones(group.size), jnp.full(group.size, 0.5 if mode == "pse" else 0.0)
    _, got = jax.jit(real.loss)(params, target, batch, jax.random.PRNGKey(1), weight, share)
    copies = replay.augment(
        group, jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), batch)
    )  # [G, L, E, ...]
    rows = jax.tree_util.tree_map(
        lambda x: jnp.swapaxes(x, 1, 2).reshape((-1,) + x.shape[1:2] + x.shape[3:]), copies
    )
    _, want = jax.jit(stored.loss)(params, target, rows, jax.random.PRNGKey(1), weight, share)
    np.testing.assert_allclose(float(got["td_loss"]), float(want["td_loss"]), rtol=1e-5)
    assert (float(got["consistency"]) > 0) == (mode == "pse")


# MADDPG draws its images the same way (train/offpolicy.py): -m slow
@pytest.mark.parametrize("alg", ["qmix", pytest.param("maddpg", marks=pytest.mark.slow)])
def test_real_replay_with_one_drawn_image_averages_to_every_image(alg):
    """``pse.replay=real``, ``pse.images=1``: the loss of a fixed replay sample, averaged over the
    draws, is its all-image loss within Monte Carlo error (TD, actor and consistency terms)."""
    env = (
        core.make("cooperative_navigation", actions="continuous")
        if alg == "maddpg"
        else core.make("wildlife", max_steps=5)
    )
    group = env.group()
    if alg == "qmix":
        batch, small, make = (
            _replay_window(env, 12),
            dict(SMALL_QMIX, seq_len=12, burn_in=2),
            qmix_algorithm,
        )
        cls = QMIXConfig
    else:
        from envs.core import AutoReset
        from envs.rollout import reset_envs, rollout

        wrapped, p = AutoReset(env), env.default_params()
        policy = lambda c, k, obs, starts: (
            c,
            jax.random.uniform(k, obs.shape[:2] + (2,), minval=-1, maxval=1),
            {},
        )  # noqa: E731
        steps = rollout(
            wrapped,
            p,
            policy,
            reset_envs(wrapped, jax.random.PRNGKey(3), p, 16),
            jnp.zeros(()),
            jax.random.PRNGKey(4),
            3,
        )[3]
        batch = jax.tree_util.tree_map(
            lambda x: jnp.swapaxes(x, 0, 1)[:, :1], replay.transitions(steps)
        )  # [16, 1, ...]
        small, make, cls = SMALL_MADDPG, maddpg_algorithm, MADDPGConfig
    algs = {
        k: make(cls(total_steps=60, pse=PSEConfig(mode="pse", weight=0.5, images=k), **small), env)
        for k in (1, "all")
    }
    params = algs[1].init_params(jax.random.PRNGKey(0))
    target = jax.tree_util.tree_map(lambda x: x * 0.9, params)
    share = jnp.linspace(1.0, 0.2, group.size)
    weight = 0.1 * share
    loss = lambda a, key: a.loss(params, target, batch, key, weight, share)[0]  # noqa: E731
    exact = float(jax.jit(functools.partial(loss, algs["all"]))(jax.random.PRNGKey(5)))
    draws = np.asarray(
        jax.jit(jax.vmap(functools.partial(loss, algs[1])))(
            jax.random.split(jax.random.PRNGKey(6), 1000)
        ),
        np.float64,
    )
    se = draws.std(ddof=1) / np.sqrt(draws.size)
    assert se > 0 and abs(draws.mean() - exact) < 4.5 * se, (draws.mean(), exact, se)


@pytest.mark.slow  # pse.replay=images, the supplement's buffer (not the default)
def test_pse_adds_the_transformed_copies_in_the_same_capacity(wildlife):
    group = wildlife.group()
    T, E = 10, 2
    tr = replay.transitions(_steps(wildlife, T, E, jax.random.PRNGKey(2)))
    plain = replay.make_buffer(capacity=400, rows=E, batch_size=4, seq_len=4)
    aug = replay.make_buffer(capacity=400, rows=E * group.size, batch_size=4, seq_len=4)
    ex = replay.example(wildlife, discrete=True)

    @jax.jit
    def fill(tr):
        s_plain = replay.add_rollout(plain, plain.init(ex), tr, None)
        s_aug = replay.add_rollout(aug, aug.init(ex), tr, group)
        moved = (
            P.augment_obs(group, tr.obs),
            P.augment_discrete_actions(group, tr.action),
        )  # [G, T, E, ...]
        return s_plain, s_aug, moved

    s_plain, s_aug, (obs_g, action_g) = fill(tr)
    assert abs(
        replay.buffer_bytes(s_aug) - replay.buffer_bytes(s_plain)
    ) <= 0.01 * replay.buffer_bytes(s_plain)
    rows = jax.device_get(
        s_aug.experience
    )  # [G*E, time, ...]: row g*E + e is env e moved by element g
    for g in range(group.size):
        for e in range(E):
            np.testing.assert_allclose(rows.obs[g * E + e, :T], obs_g[g, :, e], atol=1e-6)
            np.testing.assert_array_equal(rows.action[g * E + e, :T], action_g[g, :, e])
            np.testing.assert_array_equal(rows.reward[g * E + e, :T], tr.reward[:, e])
    with pytest.raises(ValueError, match="raise buffer_size"):
        replay.make_buffer(capacity=20, rows=E * group.size, batch_size=4, seq_len=4)


# ----------------------------------------------------------------------------------------------
# Learners
# ----------------------------------------------------------------------------------------------

SMALL_QMIX = dict(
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
)
SMALL_MADDPG = dict(
    num_envs=2,
    rollout_len=10,
    batch_size=16,
    grad_steps=1,
    learning_starts=10,
    buffer_size=400,
    hidden=(16, 16),
)


# pse's update holds none's and da's; those run with -m slow, and so does QMIX's pse update (the
# default suite trains it through the CLI in test_after_training.py and checks its loss here;
# MADDPG's variant checks the off-policy loop both share)
@pytest.mark.parametrize(
    "alg, mode",
    [
        pytest.param("qmix", "none", marks=pytest.mark.slow),
        pytest.param("qmix", "da", marks=pytest.mark.slow),
        pytest.param("qmix", "pse", marks=pytest.mark.slow),
        pytest.param("maddpg", "none", marks=pytest.mark.slow),
        ("maddpg", "pse"),
    ],
)
def test_update_runs_and_is_finite(wildlife, alg, mode):
    make, small, cfg_cls = {
        "qmix": (qmix_learner, SMALL_QMIX, QMIXConfig),
        "maddpg": (maddpg_learner, SMALL_MADDPG, MADDPGConfig),
    }[alg]
    # MADDPG's learning also waits for its buffer: 10 steps per stream per update,
    # ready from the third
    waits = alg == "maddpg"
    small = dict(small, learning_starts=30) if waits else small
    cfg = cfg_cls(total_steps=200 if waits else 60, pse=PSEConfig(mode=mode, weight=0.1), **small)
    learner = make(cfg, wildlife)
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))
    # pse.replay=real: real transitions only, the whole capacity for them
    chex.assert_shape(
        state.buffer.experience.obs, (2, 400 // 2, wildlife.n_agents, wildlife.obs_dim)
    )
    update = jax.jit(learner.update)
    counts = []
    for _ in range(4 if waits else 2):
        state, m = update(state)
        counts.append(int(m["gradient_steps"]))
        assert int(m["env_steps"]) == len(counts) * cfg.steps_per_update
    assert counts == ([0, 0, 1, 2] if waits else [1, 2])
    loss = "td_loss" if alg == "qmix" else "critic_loss"
    assert np.isfinite(m[loss]) and np.isfinite(m["grad_norm"])
    if mode == "pse":
        assert m["consistency"] > 0  # a random network is not equivariant
    else:
        assert m["consistency"] == 0
    # the online network learned: it has left its target (hard copies come every 200 steps, and
    # Polyak averaging trails it)
    assert not np.allclose(
        jax.tree_util.tree_leaves(state.target_params)[0],
        jax.tree_util.tree_leaves(state.params)[0],
    )


def test_bad_configs_are_refused(wildlife):
    with pytest.raises(ValueError, match="burn_in"):
        QMIXConfig(seq_len=10, burn_in=10)
    with pytest.raises(ValueError, match="tau"):
        MADDPGConfig(tau=0.0)
    # none and da have no consistency term: the adaptive default weight is ignored, not refused
    assert not QMIXConfig(pse=PSEConfig(mode="da")).pse.adaptive
    with pytest.raises(ValueError, match="learning_starts"):
        maddpg_learner(
            MADDPGConfig(
                buffer_size=400, num_envs=2, learning_starts=300, pse=PSEConfig(mode="none")
            ),
            wildlife,
        )


def _learns(train_fn, cfg, env, metric, key=0):
    _, m = jax.jit(train_fn(cfg, env))(jax.random.PRNGKey(key))
    rand = jax.jit(lambda k: random_policy_metrics(env, env.default_params(), k))(
        jax.random.PRNGKey(3)
    )
    return float(np.nanmean(m[metric][-5:])), float(rand[metric])


@pytest.mark.slow  # ~50 s of QMIX compiling; QMIX's updates are checked in the default suite
def test_qmix_learns_wildlife_on_a_tiny_budget(wildlife):
    """Capture rate clearly above the random policy's within 15k steps (PSE on)."""
    got, rand = _learns(
        make_train, QMIXConfig(total_steps=15_000, eps_anneal=0.5), wildlife, "capture"
    )
    assert got > rand + 0.2, (got, rand)


@pytest.mark.slow
def test_maddpg_learns_wildlife(wildlife):
    """Capture clearly above random within 120k steps (8 seeds at the default 8 gradient steps per
    update: 1.000 [1.000, 1.000]; at 2 they stayed near random, results/maddpg-grad-steps/)."""
    got, rand = _learns(make_train, MADDPGConfig(total_steps=120_000), wildlife, "capture")
    assert got > rand + 0.1, (got, rand)


# the off-policy learning checks run with -m slow (~35 s each); their updates are checked by default
@pytest.mark.parametrize(
    "alg",
    [pytest.param("qmix", marks=pytest.mark.slow), pytest.param("maddpg", marks=pytest.mark.slow)],
)
def test_learns_cooperative_navigation_on_a_tiny_budget(navigation, alg):
    """Return clearly above the random policy's within 16k (QMIX) or 30k (MADDPG) steps, PSE on."""
    if alg == "qmix":
        got, rand = _learns(
            make_train, QMIXConfig(total_steps=16_000, eps_anneal=0.5), navigation, "episode_return"
        )
    else:
        got, rand = _learns(
            make_train, MADDPGConfig(total_steps=30_000), navigation, "episode_return"
        )
    assert got > rand + 10.0, (got, rand)


# ----------------------------------------------------------------------------------------------
# Per-element trust on the replay copies
# ----------------------------------------------------------------------------------------------


def test_sample_weights_hand_case():
    share = jnp.asarray([1.0, 0.5, 0.0, 1.0])
    w = np.asarray(sample_weights(share, jnp.asarray([0, 1, 2, 2])))
    np.testing.assert_allclose(w, np.array([1.0, 0.5, 0.0, 0.0]) / 0.375)  # normalised to mean 1
    np.testing.assert_allclose(
        np.asarray(sample_weights(jnp.ones(4), jnp.asarray([3, 0]))), [1.0, 1.0]
    )


def test_replay_copies_carry_their_element(wildlife):
    tr = replay.example(wildlife, True)
    tr = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (5, 2) + x.shape), tr)  # [T, E, ...]
    G = wildlife.group().size
    aug = replay.augment(wildlife.group(), tr)
    chex.assert_shape(aug.element, (G, 5, 2))
    np.testing.assert_array_equal(np.asarray(aug.element[:, 0, 0]), np.arange(G))
    assert int(tr.element.max()) == 0


# the weights are the shared off-policy code's (td_weights); MADDPG's case -m slow
@pytest.mark.parametrize("alg", ["qmix", pytest.param("maddpg", marks=pytest.mark.slow)])
def test_distrusted_copies_drop_out_of_the_td_loss(wildlife, alg):
    """share = (1, 0, ...): a batch of a real row and a stored copy's row (``pse.replay=images``)
    gives the real row's TD loss."""
    pcfg = PSEConfig(mode="da", replay="images", images="all")
    if alg == "qmix":
        cfg = QMIXConfig(seq_len=12, burn_in=2, hidden=(16,), gru_features=16, pse=pcfg)
        algo = qmix_algorithm(cfg, wildlife)
        key_stat = "td_loss"
    else:
        cfg = MADDPGConfig(hidden=(16,), pse=pcfg)
        algo = maddpg_algorithm(cfg, wildlife)
        key_stat = "critic_loss"
    params = jax.jit(algo.init_params)(jax.random.PRNGKey(0))
    L = algo.seq_len
    k_o, k_a, k_r = jax.random.split(jax.random.PRNGKey(1), 3)
    ex = replay.example(wildlife, True)
    batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (2, L) + x.shape), ex)
    batch = batch._replace(
        obs=jax.random.uniform(k_o, batch.obs.shape),
        next_obs=jax.random.uniform(k_o, batch.obs.shape) * 0.5,
        action=jax.random.randint(k_a, batch.action.shape, 0, 5),
        reward=jax.random.normal(k_r, batch.reward.shape),
        element=jnp.asarray([[0] * L, [3] * L]),
    )
    G = wildlife.group().size
    share = jnp.zeros(G).at[0].set(1.0)
    zero = jnp.zeros(G)
    loss = jax.jit(algo.loss)
    _, both = loss(params, params, batch, jax.random.PRNGKey(2), zero, share)
    real = jax.tree_util.tree_map(lambda x: x[:1], batch)
    _, alone = loss(params, params, real, jax.random.PRNGKey(2), zero, jnp.ones(G))
    np.testing.assert_allclose(float(both[key_stat]), float(alone[key_stat]), rtol=1e-5)
    _, full = loss(params, params, batch, jax.random.PRNGKey(2), zero, jnp.ones(G))
    assert (
        abs(float(full[key_stat]) - float(alone[key_stat])) > 1e-4
    )  # the copy's row does count at full trust


# QMIX's variant compiles for ~65 s on 2 cores: slow; MADDPG's covers the shared off-policy path
# test_distrusted_copies_drop_out_of_the_td_loss checks the off-policy weights in the default suite
@pytest.mark.parametrize(
    "alg",
    [pytest.param("qmix", marks=pytest.mark.slow), pytest.param("maddpg", marks=pytest.mark.slow)],
)
def test_adaptive_offpolicy_trusts_each_element_by_its_breaking(alg):
    """Drift 8 on wildlife under D4: the quarter turns lose their trust, the
    reflection f keeps it."""
    env = core.make("wildlife", group="d4", noise=8)
    pcfg = PSEConfig(mode="pse", weight="adaptive", measure_samples=16, remeasure_every=1)
    if alg == "qmix":
        cfg = QMIXConfig(
            total_steps=200,
            num_envs=2,
            rollout_len=50,
            buffer_size=1600,
            seq_len=20,
            burn_in=2,
            learning_starts=20,
            batch_size=4,
            hidden=(16,),
            gru_features=16,
            pse=pcfg,
        )
        learner = qmix_learner(cfg, env)
    else:
        cfg = MADDPGConfig(
            total_steps=200,
            num_envs=2,
            rollout_len=50,
            buffer_size=1600,
            learning_starts=20,
            batch_size=16,
            hidden=(16,),
            pse=pcfg,
        )
        learner = maddpg_learner(cfg, env)
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))
    chex.assert_shape(state.trust, (8,))
    state, m = jax.jit(learner.update)(state)
    state, m = jax.jit(learner.update)(state)
    assert float(state.trust[0]) == 1.0
    # f is exact: its reward gap and MMD^2 stay within 3 standard errors of zero, so its trust is
    # 1 (in every draw seen), far above the broken quarter turns'
    assert float(m["trust_f"]) > 0.9, m["trust_f"]
    for g in ("r90", "r180", "r270"):
        assert float(m[f"trust_{g}"]) < 0.3, (g, m[f"trust_{g}"])
    for k in ("consistency", "consistency_weight", "symmetry_trust"):
        assert np.isfinite(m[k]), k


@pytest.mark.parametrize("alg", ["qmix", "maddpg"])
def test_feature_norm_off_drops_every_input_layer_norm(wildlife, alg):
    """``alg.feature_norm=false`` (formation's default): no layer norm of an observation or a
    global state is left in any network (agent Q and mixer, actor and critic);
    on, they are there."""
    make, config = (
        (qmix_algorithm, QMIXConfig) if alg == "qmix" else (maddpg_algorithm, MADDPGConfig)
    )

    def norms(feature_norm):
        algo = make(config(hidden=(16,), feature_norm=feature_norm), wildlife)
        shapes = jax.eval_shape(algo.init_params, jax.random.PRNGKey(0))
        paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(shapes)]
        return [p for p in paths if "LayerNorm" in p]

    assert norms(False) == []
    assert len(norms(True)) >= 4  # scale and bias of both networks' input norms
