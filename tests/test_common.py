"""GAE, ValueNorm, AutoReset, episode metrics, the random baseline, and the
recurrent actor's resets."""

import functools

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.core import AutoReset, AutoResetState, EpisodeStats
from envs.rollout import episode_metrics, random_policy_metrics
from envs.wildlife import WildlifeMonitoring, WildlifeState
from pse_jax.nets import Actor, Critic, LayerNorm, ResetGRU, Torso
from train.common import ValueNorm, gae

# ----------------------------------------------------------------------------------------------
# GAE
# ----------------------------------------------------------------------------------------------


def test_gae_hand_computed():
    gamma, lam = 0.9, 0.8
    # time-major [T=4, E=2]. Env 0 terminates at t=2 (its boot value 9.0 must be ignored);
    # env 1 is truncated at t=1 (it bootstraps from the pre-reset state's value 7.0, but the
    # recursion is cut there: t=2 belongs to the next episode).
    rewards = [[1.0, 0.0], [2.0, 1.0], [3.0, 0.0], [4.0, 1.0]]
    values = [[0.5, 1.0], [1.0, 2.0], [1.5, 0.5], [2.0, 1.0]]
    boot = [[1.0, 2.0], [1.5, 7.0], [9.0, 1.0], [2.5, 3.0]]
    term = [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]
    done = [[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 0.0]]

    # plain-Python recursion:
    #   delta_t = r_t + gamma (1 - term_t) boot_t - v_t
    #   A_t = delta_t + gamma lam (1 - done_t) A_{t+1},  A_T = 0;  R_t = A_t + v_t
    T, E = 4, 2
    exp_adv = [[0.0] * E for _ in range(T)]
    for e in range(E):
        nxt = 0.0
        for t in reversed(range(T)):
            delta = rewards[t][e] + gamma * (1 - term[t][e]) * boot[t][e] - values[t][e]
            nxt = delta + gamma * lam * (1 - done[t][e]) * nxt
            exp_adv[t][e] = nxt
    # worked by hand for env 0: deltas 1.4, 2.35, 1.5, 4.25
    #   -> A = 1.4 + 0.72 * 3.43, 2.35 + 0.72 * 1.5, 1.5, 4.25
    # env 1: deltas 0.8, 5.3, 0.4, 2.7 -> A = 0.8 + 0.72 * 5.3, 5.3, 0.4 + 0.72 * 2.7, 2.7
    np.testing.assert_allclose(np.array(exp_adv)[:, 0], [3.8696, 3.43, 1.5, 4.25], rtol=1e-9)
    np.testing.assert_allclose(np.array(exp_adv)[:, 1], [4.616, 5.3, 2.344, 2.7], rtol=1e-9)

    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    adv, ret = gae(f(rewards), f(values), f(boot), f(term), jnp.asarray(done, bool), gamma, lam)
    chex.assert_shape([adv, ret], (T, E))
    np.testing.assert_allclose(adv, exp_adv, rtol=1e-5)
    np.testing.assert_allclose(ret, np.array(exp_adv) + np.array(values), rtol=1e-5)


def test_gae_lambda_one_no_ends_is_discounted_return():
    # with lambda 1, gamma 0.5, no ends and a final bootstrap: R_0 = sum_k 0.5^k r_k + 0.5^T V_T
    r = jnp.ones((3, 1))
    v = jnp.zeros((3, 1))
    boot = jnp.array([[0.0], [0.0], [8.0]])
    z = jnp.zeros((3, 1))
    _, ret = gae(r, v, boot, z, z, 0.5, 1.0)
    np.testing.assert_allclose(
        ret[:, 0], [1 + 0.5 + 0.25 + 0.125 * 8, 1 + 0.5 + 0.25 * 8, 1 + 0.5 * 8]
    )


# ----------------------------------------------------------------------------------------------
# ValueNorm
# ----------------------------------------------------------------------------------------------


def test_value_norm():
    vn = ValueNorm.create()
    x = jnp.array([1.0, 5.0, -2.0])
    # before any update it is the identity
    np.testing.assert_array_equal(vn.normalize(x), x)
    np.testing.assert_array_equal(vn.denormalize(x), x)
    # constant data: the debiased mean is the data mean despite beta close to 1
    c = vn
    for _ in range(10):
        c = c.update(jnp.full((8,), 3.0))
    mean, std = c.stats()
    assert float(mean) == pytest.approx(3.0, rel=1e-4)
    assert float(std) == pytest.approx(0.1, rel=1e-3)  # variance floor 1e-2
    assert float(c.normalize(jnp.float32(3.0))) == pytest.approx(0.0, abs=1e-3)
    np.testing.assert_allclose(c.denormalize(c.normalize(x)), x, rtol=1e-5, atol=1e-5)
    # two-valued data: mean 2, std 1
    d = vn
    for _ in range(5):
        d = d.update(jnp.array([1.0, 3.0, 1.0, 3.0]))
    mean, std = d.stats()
    assert float(mean) == pytest.approx(2.0, rel=1e-4)
    assert float(std) == pytest.approx(1.0, rel=1e-3)
    np.testing.assert_allclose(d.normalize(jnp.array([1.0, 3.0])), [-1.0, 1.0], atol=1e-3)
    np.testing.assert_allclose(d.denormalize(d.normalize(x)), x, rtol=1e-5, atol=1e-5)
    # tracks a shift with a fast beta
    e = ValueNorm.create(beta=0.5)
    for _ in range(30):
        e = e.update(jnp.full((4,), -7.0))
    assert float(e.stats()[0]) == pytest.approx(-7.0, rel=1e-5)


# ----------------------------------------------------------------------------------------------
# AutoReset
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_env():
    return WildlifeMonitoring(max_steps=3)


@pytest.fixture(scope="module")
def wrapped(short_env):
    return AutoReset(short_env)


@pytest.fixture(scope="module")
def wstep(wrapped):
    return jax.jit(wrapped.step)


def test_auto_reset_after_truncation(short_env, wrapped, wstep):
    env = short_env
    params = env.default_params().replace(poacher_move_prob=jnp.float32(0.0))
    obs0, state = wrapped.reset(jax.random.PRNGKey(0), params)
    chex.assert_shape(obs0, (env.n_agents, env.obs_dim))
    assert int(state.stats.episode_length) == 0
    stay = jnp.zeros((env.n_agents,), jnp.int32)  # nobody moves, the poacher stays: no capture
    first_state = state.env_state
    for t in range(2):
        obs, state, reward, term, trunc, info = wstep(
            jax.random.PRNGKey(10 + t), state, stay, params
        )
        assert not bool(info["done"])
        np.testing.assert_array_equal(obs, info["final_obs"])  # no reset yet
        assert int(state.stats.episode_length) == t + 1
        assert float(state.stats.episode_return) == pytest.approx(-0.05 * (t + 1))
    prev = state.env_state
    key = jax.random.PRNGKey(99)
    obs, state, reward, term, trunc, info = wstep(key, state, stay, params)
    assert bool(info["done"]) and bool(trunc) and not bool(term)
    # the returned obs/state are a fresh reset drawn with the wrapper's reset key
    key_step, key_reset = jax.random.split(key)
    reset_obs, reset_state = env.reset(key_reset, params)
    np.testing.assert_array_equal(obs, reset_obs)
    np.testing.assert_array_equal(state.env_state.agents, reset_state.agents)
    np.testing.assert_array_equal(state.env_state.poacher, reset_state.poacher)
    assert int(state.env_state.t) == 0
    # final_obs / final_state are of the state the step reached, before the reset
    pre_obs, pre_state, *_ = env.step(key_step, prev, stay, params)
    np.testing.assert_array_equal(info["final_obs"], pre_obs)
    np.testing.assert_array_equal(pre_state.agents, first_state.agents)  # everyone stayed
    np.testing.assert_array_equal(info["final_state"].agents, pre_state.agents)
    assert int(info["final_state"].t) == 3
    assert float(env.global_state(info["final_state"])[-1]) == pytest.approx(
        1.0
    )  # t / max_steps = 3 / 3
    assert not np.array_equal(info["final_obs"], obs)
    # the finished episode's statistics, and fresh ones for the next
    ep = info["episode"]
    assert float(ep.episode_return) == pytest.approx(-0.15)
    assert int(ep.episode_length) == 3
    assert float(ep.metrics["capture"]) == 0.0
    assert float(state.stats.episode_return) == 0.0
    assert int(state.stats.episode_length) == 0
    assert float(state.stats.metrics["capture"]) == 0.0
    np.testing.assert_allclose(wrapped.global_state(state), env.global_state(reset_state))


def test_auto_reset_after_capture(short_env, wrapped, wstep):
    env = short_env
    params = env.default_params()
    s = WildlifeState(
        agents=jnp.array([[3, 2], [4, 3], [0, 0]], jnp.int32),
        poacher=jnp.array([3, 3], jnp.int32),
        t=jnp.int32(1),
    )
    stats = EpisodeStats(
        episode_return=jnp.float32(-0.05),
        episode_length=jnp.int32(1),
        metrics={"capture": jnp.float32(0.0)},
    )
    obs, state, reward, term, trunc, info = wstep(
        jax.random.PRNGKey(1), AutoResetState(s, stats), jnp.array([1, 0, 0], jnp.int32), params
    )
    assert bool(term) and bool(info["done"])
    np.testing.assert_allclose(reward, 1.95, rtol=1e-6)
    ep = info["episode"]
    assert float(ep.episode_return) == pytest.approx(-0.05 + 1.95)
    assert int(ep.episode_length) == 2
    assert float(ep.metrics["capture"]) == 1.0
    assert int(state.env_state.t) == 0 and int(state.stats.episode_length) == 0
    assert float(state.stats.metrics["capture"]) == 0.0


@pytest.mark.parametrize("name,chunk", [("wildlife", 1), ("predator_prey", None)])
def test_step_envs_equals_vmapped_step(name, chunk):
    """The batched step resets only the done envs, all at once or a chunk at a time; its
    observations, states, episode statistics and final observations are those of ``vmap(step)``,
    also when more envs end together than a large chunk (16 small ones) holds and under an outer
    vmap over two noise levels. Wildlife's envs start at staggered times, half of them together.
    A discrete env matches exactly; MPE's float dynamics to float32 rounding (XLA fuses them
    differently)."""
    from envs.core import make

    options = {"max_steps": 4} if name == "wildlife" else {}  # synchronised time limits
    env = make(name, **options)
    wrapped, num_envs = AutoReset(env), 40 if name == "wildlife" else 7
    params = [make(name, noise=level, **options).default_params() for level in (0.0, 3.0)]
    params = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *params)

    def both(params, key):
        obs, state = jax.vmap(wrapped.reset, in_axes=(0, None))(
            jax.random.split(key, num_envs), params
        )
        if name == "wildlife":  # half start together, the others 1-3 steps into their episodes
            t = jnp.where(jnp.arange(num_envs) < 20, 0, jnp.arange(num_envs) % 4).astype(jnp.int32)
            state = state.replace(env_state=state.env_state.replace(t=t))

        def body(carry, k):
            ref, new = carry
            k_act, k_step, k_reset = jax.random.split(k, 3)
            actions = env.action_space.sample(k_act, (num_envs, env.n_agents))
            keys = jax.random.split(k_step, num_envs)
            reset_keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(
                k_reset, jnp.arange(num_envs)
            )
            a = jax.vmap(wrapped.step, in_axes=(0, 0, 0, None, 0))(
                keys, ref, actions, params, reset_keys
            )
            b = wrapped.step_envs(keys, new, actions, params, k_reset, reset_chunk=chunk)
            return (a[1], b[1]), (a, b)

        return jax.lax.scan(body, (state, state), jax.random.split(key, 30))[1]

    ref, new = jax.jit(jax.vmap(both))(params, jax.random.split(jax.random.PRNGKey(3), 2))
    n_done = ref[5]["done"].sum(-1)
    if name == "wildlife":  # some of them, more than a large chunk (16) holds: both chunk sizes
        assert bool(((n_done > 16) & (n_done < num_envs)).any()) and bool(
            ((n_done > 0) & (n_done < 16)).any()
        )
    else:
        assert bool((n_done == num_envs).any())  # every env at once (the all-done path)
    for (path, a), b in zip(
        jax.tree_util.tree_flatten_with_path(ref)[0], jax.tree_util.tree_leaves(new)
    ):
        if name == "wildlife" or not jnp.issubdtype(a.dtype, jnp.floating):
            np.testing.assert_array_equal(a, b, err_msg=jax.tree_util.keystr(path))
        else:
            np.testing.assert_allclose(
                a, b, rtol=1e-5, atol=1e-4, err_msg=jax.tree_util.keystr(path)
            )


# ----------------------------------------------------------------------------------------------
# Episode metrics and the random baseline
# ----------------------------------------------------------------------------------------------


def _info(done, ret, length, capture):
    return {
        "done": jnp.asarray(done, bool),
        "episode": EpisodeStats(
            episode_return=jnp.asarray(ret, jnp.float32),
            episode_length=jnp.asarray(length, jnp.int32),
            metrics={"capture": jnp.asarray(capture, jnp.float32)},
        ),
    }


def test_episode_metrics_hand_case():
    # [T=2, E=3]; the finished episodes are (0,1), (1,0), (1,2); the others hold junk running values
    info = _info(
        done=[[0, 1, 0], [1, 0, 1]],
        ret=[[99.0, 2.0, 99.0], [-1.0, 99.0, 5.0]],
        length=[[50, 10, 50], [20, 50, 30]],
        capture=[[9.0, 1.0, 9.0], [0.0, 9.0, 1.0]],
    )
    m = episode_metrics(info, ("capture",))
    assert float(m["episodes"]) == 3
    assert float(m["episode_return"]) == pytest.approx((2.0 - 1.0 + 5.0) / 3)
    assert float(m["episode_length"]) == pytest.approx(20.0)
    assert float(m["capture"]) == pytest.approx(2 / 3)


def test_episode_metrics_nan_when_none_finished():
    info = _info(done=[[0, 0]], ret=[[1.0, 2.0]], length=[[3, 4]], capture=[[1.0, 0.0]])
    m = episode_metrics(info, ("capture",))
    assert float(m["episodes"]) == 0
    for k in ("episode_return", "episode_length", "capture"):
        assert np.isnan(float(m[k])), k


def test_random_policy_metrics():
    env = WildlifeMonitoring()
    m = jax.jit(lambda p, k: random_policy_metrics(env, p, k, num_envs=16, num_steps=200))(
        env.default_params(), jax.random.PRNGKey(0)
    )
    assert float(m["episodes"]) > 10
    assert 0.0 < float(m["capture"]) < 1.0
    assert 1.0 <= float(m["episode_length"]) <= env.max_steps
    # return = -0.05 per step + at least 2 per capture
    assert (
        float(m["episode_return"])
        >= -0.05 * float(m["episode_length"]) + 2 * float(m["capture"]) - 1e-4
    )
    # box actions are drawn uniformly from the box
    from envs import core

    nav = core.make("cooperative_navigation", actions="continuous")
    m = jax.jit(lambda p, k: random_policy_metrics(nav, p, k, num_envs=8))(
        nav.default_params(), jax.random.PRNGKey(0)
    )
    assert float(m["episodes"]) >= 8 and float(m["episode_return"]) < 0


# ----------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------


def test_recurrent_actor_resets_hidden_state():
    """The recurrent state is zeroed where ``resets`` is true (episode ends inside a sequence)."""
    L, B, d, k = 6, 3, 4, 3
    actor = Actor(n_actions=5, hidden=(16,), recurrent=True, gru_features=8)
    k_obs, k_h, k_h2, k_init = jax.random.split(jax.random.PRNGKey(0), 4)
    obs = jax.random.normal(k_obs, (L, B, d))
    h0 = jax.random.normal(k_h, (B, 8))
    resets = np.zeros((L, B), bool)
    resets[k, [0, 2]] = True  # envs 0 and 2 start a new episode at step k, env 1 does not
    resets = jnp.asarray(resets)
    params = actor.init(k_init, actor.initial_hidden((B,)), obs, resets)
    apply = jax.jit(actor.apply)

    h_full, logits_full = apply(params, h0, obs, resets)
    chex.assert_shape(logits_full, (L, B, 5))
    chex.assert_shape(h_full, (B, 8))

    # a fresh sequence from step k, whatever hidden state it is handed, with a reset at its start
    fresh_resets = resets[k:].at[0].set(True)
    h_fresh, logits_fresh = apply(params, jax.random.normal(k_h2, (B, 8)), obs[k:], fresh_resets)
    for b in (0, 2):
        np.testing.assert_allclose(logits_full[k:, b], logits_fresh[:, b], atol=1e-6)
        np.testing.assert_allclose(h_full[b], h_fresh[b], atol=1e-6)
    # env 1 carried its state through step k: it differs from the fresh start
    assert not np.allclose(h_full[1], h_fresh[1], atol=1e-4)
    assert not np.allclose(logits_full[k:, 1], logits_fresh[:, 1], atol=1e-7)
    # and before step k the initial hidden state matters (so the reset is what removes it)
    h_zero, logits_zero = apply(params, jnp.zeros((B, 8)), obs, resets)
    assert not np.allclose(logits_full[:k], logits_zero[:k], atol=1e-7)
    np.testing.assert_allclose(np.asarray(h_zero)[[0, 2]], np.asarray(h_full)[[0, 2]], atol=1e-6)


class _FlaxGRU(nn.Module):
    """The reference: ``nn.GRUCell`` scanned over time, the state zeroed where ``reset``."""

    features: int

    @functools.partial(
        nn.scan, variable_broadcast="params", split_rngs={"params": False}, in_axes=0, out_axes=0
    )
    @nn.compact
    def __call__(self, carry, xs):
        x, reset = xs
        carry = jnp.where(reset[..., None], jnp.zeros_like(carry), carry)
        return nn.GRUCell(self.features)(carry, x)


def test_gru_is_flax_gru_cell_with_its_gradients():
    """``ResetGRU`` (one input matmul, a hand-written backward pass) is ``nn.GRUCell`` over time:
    the same parameters from the same key, the same states, and the same gradients with respect
    to every parameter, the initial state and the inputs, through resets inside the sequence."""
    L, B, d, h = 9, 5, 7, 6
    ks = jax.random.split(jax.random.PRNGKey(0), 6)
    x = jax.random.normal(ks[0], (L, B, d))
    resets = jax.random.bernoulli(ks[1], 0.3, (L, B))
    h0 = jax.random.normal(ks[2], (B, h))
    w_seq, w_last = jax.random.normal(ks[3], (L, B, h)), jax.random.normal(ks[4], (B, h))
    ours, ref = ResetGRU(h), _FlaxGRU(h)
    # (jitted: one compile each, instead of one per eager operation)
    params = jax.jit(ours.init)(ks[5], h0, (x, resets))
    chex.assert_trees_all_equal(params, jax.jit(ref.init)(ks[5], h0, (x, resets)))

    def loss(model):
        def f(params, h0, x):
            h_last, hs = model.apply(params, h0, (x, resets))
            return jnp.sum(hs * w_seq) + jnp.sum(jnp.sin(h_last) * w_last)

        return f

    chex.assert_trees_all_close(
        jax.jit(ours.apply)(params, h0, (x, resets)),
        jax.jit(ref.apply)(params, h0, (x, resets)),
        atol=1e-6,
    )
    grads = jax.jit(jax.grad(loss(ours), argnums=(0, 1, 2)))(params, h0, x)
    ref_grads = jax.jit(jax.grad(loss(ref), argnums=(0, 1, 2)))(params, h0, x)
    chex.assert_trees_all_close(grads, ref_grads, atol=1e-5)
    assert (
        float(jnp.abs(grads[1]).max()) > 1e-3
    )  # the initial state's gradient is not trivially zero


def test_feedforward_actor_and_critic_shapes():
    actor = Actor(n_actions=5, hidden=(8,))
    obs = jnp.ones((2, 3, 4))
    resets = jnp.zeros((2, 3), bool)
    h = actor.initial_hidden((3,))
    chex.assert_shape(h, (3, 1))
    params = actor.init(jax.random.PRNGKey(0), h, obs, resets)
    h2, logits = actor.apply(params, h, obs, resets)
    chex.assert_shape(logits, (2, 3, 5))
    np.testing.assert_array_equal(h2, h)  # the feed-forward actor passes hidden through
    critic = Critic(n_agents=3, hidden=(8,))
    gs = jnp.ones((2, 6))
    cp = critic.init(jax.random.PRNGKey(1), gs)
    chex.assert_shape(critic.apply(cp, gs), (2, 3))


def test_layer_norm_is_flax_layer_norm():
    """Statistics as matrix-vector products change nothing but rounding: same parameters, same
    outputs, including inputs with a large mean (where the fast variance loses digits)."""
    x = jax.random.normal(jax.random.PRNGKey(0), (7, 5, 13)) * 3.0 + jnp.arange(13.0)
    ours, ref = LayerNorm(), nn.LayerNorm()
    params = ours.init(jax.random.PRNGKey(1), x)
    chex.assert_trees_all_equal_shapes_and_dtypes(params, ref.init(jax.random.PRNGKey(1), x))
    params = jax.tree_util.tree_map(
        lambda p: p + jax.random.normal(jax.random.PRNGKey(2), p.shape), params
    )
    chex.assert_trees_all_close(ours.apply(params, x), ref.apply(params, x), atol=2e-5)


class _ConcatTorso(nn.Module):
    hidden: tuple
    feature_norm: bool

    @nn.compact
    def __call__(self, x):
        x = nn.LayerNorm(name="LayerNorm_0")(x) if self.feature_norm else x
        for j, h in enumerate(self.hidden):
            x = nn.relu(
                nn.Dense(h, kernel_init=nn.initializers.orthogonal(np.sqrt(2)), name=f"Dense_{j}")(
                    x
                )
            )
        return x


class _ConcatCritic(nn.Module):
    """The critic as written before ``agent_first_layer``: flax's LayerNorm and MLP on
    ``[s; onehot(i)]``."""

    hidden: tuple
    feature_norm: bool

    @nn.compact
    def __call__(self, state, onehot):
        x = _ConcatTorso(self.hidden, self.feature_norm, name="Torso_0")(
            jnp.concatenate([state, onehot], axis=-1)
        )
        return nn.Dense(1, kernel_init=nn.initializers.orthogonal(1.0), name="Dense_0")(x)[..., 0]


@pytest.mark.parametrize("hidden,feature_norm", [((16, 8), True), ((16,), False), ((), True)])
def test_critic_is_an_mlp_on_state_and_agent_id(hidden, feature_norm):
    """``Critic`` computes every agent's value from the state once; it must equal the MLP on each
    concatenation ``[s; onehot(i)]`` with the same parameters (the same tree and initial values
    from the same key), in values and in gradients."""
    n, d_s = 3, 11
    state = jax.random.normal(jax.random.PRNGKey(0), (4, 5, d_s)) * 4.0 + 2.0
    onehot = jnp.broadcast_to(jnp.eye(n), state.shape[:-1] + (n, n))
    states = jnp.broadcast_to(state[..., None, :], state.shape[:-1] + (n, d_s))
    critic, ref = (
        Critic(n_agents=n, hidden=hidden, feature_norm=feature_norm),
        _ConcatCritic(hidden, feature_norm),
    )
    # jitted: flax's eager init and apply dispatch op by op, which costs more than compiling them
    params = jax.jit(critic.init)(jax.random.PRNGKey(1), state)
    chex.assert_trees_all_equal(params, jax.jit(ref.init)(jax.random.PRNGKey(1), states, onehot))
    params = jax.tree_util.tree_map(
        lambda p: p + 0.3 * jax.random.normal(jax.random.PRNGKey(2), p.shape), params
    )
    ours = jax.jit(lambda p: critic.apply(p, state))
    reference = jax.jit(lambda p: ref.apply(p, states, onehot))
    values = ours(params)
    chex.assert_shape(values, (4, 5, n))
    chex.assert_trees_all_close(values, reference(params), atol=1e-4, rtol=1e-5)
    assert float(jnp.abs(values[..., 0] - values[..., 1]).max()) > 1e-3  # the id matters
    grad = lambda f: jax.jit(jax.grad(lambda p: jnp.sum(jnp.sin(f(p)))))  # noqa: E731
    chex.assert_trees_all_close(grad(ours)(params), grad(reference)(params), atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("hidden,feature_norm", [((16, 8), True), ((), True), ((16,), False)])
def test_torso_is_flax_layer_norm_and_dense(hidden, feature_norm):
    """``Torso`` folds its layer norm into the first layer; it must stay ``nn.LayerNorm`` then
    ``nn.Dense`` layers: the same parameter tree and initial values, outputs and gradients."""
    x = jax.random.normal(jax.random.PRNGKey(0), (6, 4, 9)) * 2.0 + 1.0
    ours, ref = Torso(hidden, "relu", feature_norm), _ConcatTorso(hidden, feature_norm)
    params = jax.jit(ours.init)(jax.random.PRNGKey(1), x)  # jitted: eager flax dispatches op by op
    chex.assert_trees_all_equal(params, jax.jit(ref.init)(jax.random.PRNGKey(1), x))
    params = jax.tree_util.tree_map(
        lambda p: p + 0.3 * jax.random.normal(jax.random.PRNGKey(2), p.shape), params
    )
    chex.assert_trees_all_close(
        jax.jit(ours.apply)(params, x), jax.jit(ref.apply)(params, x), atol=1e-4, rtol=1e-5
    )
    grad = lambda m: jax.jit(jax.grad(lambda p: jnp.sum(jnp.sin(m.apply(p, x)))))  # noqa: E731
    chex.assert_trees_all_close(grad(ours)(params), grad(ref)(params), atol=1e-4, rtol=1e-4)


def test_every_numeric_option_of_every_algorithm_has_its_range_in_one_place():
    """A numeric option added to an algorithm without a valid range in ``train.common.RANGES``
    fails here; and each range refuses a value just outside it with a line naming the field."""
    import dataclasses

    from pse_jax.errors import ConfigError
    from train.common import RANGES
    from train.maddpg import MADDPGConfig
    from train.mappo import MAPPOConfig
    from train.qmix import QMIXConfig

    for config in (MAPPOConfig, QMIXConfig, MADDPGConfig):
        for field in dataclasses.fields(config):
            default = field.default
            numeric = isinstance(default, int | float) and not isinstance(default, bool)
            if numeric and field.name != "total_steps":
                assert field.name in RANGES, f"{config.__name__}.{field.name} has no range"
            valid = RANGES.get(field.name)
            if valid is None:
                continue
            assert valid.holds(default), (config.__name__, field.name, default)
            outside = (valid.low - 1 if valid.low_ok else valid.low) if valid.low > -1e9 else None
            if outside is not None:
                with pytest.raises(ConfigError, match=rf"^{field.name} must be "):
                    config(**{field.name: outside})
