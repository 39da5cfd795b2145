"""The MPE particle tasks (cooperative navigation, predator-prey): API, exact D4 equivariance,
ground-noise statistics and symmetry, walls, obstacles, hand-built rewards and metrics, bad input,
and tiny-budget learning."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs import core
from envs.mpe import CooperativeNavigation, NavState, PredatorPrey, PreyState, make_params
from envs.rollout import random_policy_metrics
from pse_jax.pse import PSEConfig
from train import make_train
from train.mappo import MAPPOConfig

STAY, UP, DOWN, LEFT, RIGHT = range(5)  # MPE_MOVES order
TASKS = ["cooperative_navigation", "predator_prey"]
HYP = settings(max_examples=20, deadline=None)

NAV = core.make("cooperative_navigation")
PP = core.make("predator_prey")
LIM = NAV.half_width - NAV.agent_radius  # 22.5: the furthest a particle centre may go
REACH = PP.obstacle_radius + PP.agent_radius  # 6.5: rim distance of a predator (and of the prey)


@pytest.fixture(scope="module", params=TASKS)
def env(request):
    return core.make(request.param)


@functools.cache
def jstep(env):
    return jax.jit(env.step)


def nav_state(agents, landmarks, t=0):
    return NavState(
        agents=jnp.asarray(agents, jnp.float32),
        landmarks=jnp.asarray(landmarks, jnp.float32),
        t=jnp.asarray(t, jnp.int32),
    )


def prey_state(agents, prey, obstacles, prey_velocity=(0.0, 0.0), t=0):
    return PreyState(
        agents=jnp.asarray(agents, jnp.float32),
        prey=jnp.asarray(prey, jnp.float32),
        prey_velocity=jnp.asarray(prey_velocity, jnp.float32),
        obstacles=jnp.asarray(obstacles, jnp.float32),
        t=jnp.asarray(t, jnp.int32),
    )


def acts(*a):
    return jnp.asarray(a, jnp.int32)


P0 = make_params()  # noise 0: deterministic
FAR_OBSTACLES = [[-18.0, 18.0], [18.0, -18.0]]  # out of the way of hand cases near the centre


# ----------------------------------------------------------------------------------------------
# API and shapes
# ----------------------------------------------------------------------------------------------


def test_reset_step_shapes_and_dtypes(env):
    params = env.default_params()
    n = env.n_agents
    obs, state = env.reset(jax.random.PRNGKey(0), params)
    if isinstance(env, CooperativeNavigation):
        assert env.obs_dim == 2 + 2 * (env.n_landmarks + n - 1) == 12
        assert env.state_dim == 2 * (n + env.n_landmarks) + 1 == 13
        chex.assert_shape([state.agents, state.landmarks], (3, 2))
        assert (
            env.metric_names == ("landmarks_covered", "collisions")
            and env.task_metric == "landmarks_covered"
        )
        # reset places every particle inside the arena
        assert float(jnp.abs(jnp.concatenate([state.agents, state.landmarks])).max()) <= LIM
    else:
        assert isinstance(env, PredatorPrey)
        assert env.obs_dim == 2 + 2 * (2 + n - 1 + env.n_obstacles) == 14
        assert env.state_dim == 2 * (n + 2 + env.n_obstacles) + 1 == 15
        chex.assert_shape([state.agents, state.obstacles], [(3, 2), (2, 2)])
        chex.assert_shape([state.prey, state.prey_velocity], (2,))
        np.testing.assert_array_equal(state.prey_velocity, [0, 0])
        assert env.metric_names == ("touches",) and env.task_metric == "touches"
    assert env.max_steps == 25 and env.action_space.n == 5
    chex.assert_shape(obs, (n, env.obs_dim))
    chex.assert_type(obs, jnp.float32)
    np.testing.assert_array_equal(obs, env.observe(state))
    assert int(state.t) == 0
    gs = env.global_state(state)
    chex.assert_shape(gs, (env.state_dim,))
    chex.assert_type(gs, jnp.float32)

    obs2, state2, reward, terminated, truncated, info = jstep(env)(
        jax.random.PRNGKey(1), state, jax.random.randint(jax.random.PRNGKey(2), (n,), 0, 5), params
    )
    chex.assert_shape(obs2, (n, env.obs_dim))
    chex.assert_type([obs2, reward], jnp.float32)
    chex.assert_shape(reward, (n,))
    chex.assert_shape([terminated, truncated], ())
    assert terminated.dtype == jnp.bool_ and truncated.dtype == jnp.bool_
    assert set(info["metrics"]) == set(env.metric_names)
    chex.assert_shape(list(info["metrics"].values()), ())
    chex.assert_type(list(info["metrics"].values()), jnp.float32)
    chex.assert_trees_all_equal_shapes_and_dtypes(state, state2)
    np.testing.assert_array_equal(obs2, env.observe(state2))
    assert int(state2.t) == 1
    assert env.global_state(state2)[-1] == pytest.approx(1 / 25)


INTERIOR_OBSTACLES = jnp.asarray([[-10.0, 2.0], [10.0, -2.0]])  # away from the walls and each other


@functools.cache
def _rollout_fn(env, batch=64, steps=200):
    """A random-action rollout from resets: ``(states, reward, terminated, truncated, metrics)``
    after every step. With ``fixed`` (predator-prey) the obstacles are ``obstacles``
    instead of random."""

    def fn(key, params, obstacles, fixed):
        k_reset, k_run = jax.random.split(key)
        _, s = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, batch), params)
        if isinstance(env, PredatorPrey):
            obs_pos = jnp.where(fixed, jnp.broadcast_to(obstacles, s.obstacles.shape), s.obstacles)
            keep_out = jax.vmap(env.push_out, in_axes=(0, 0, None))
            s = s.replace(
                obstacles=obs_pos,
                agents=jnp.where(fixed, keep_out(s.agents, obs_pos, REACH), s.agents),
                prey=jnp.where(fixed, keep_out(s.prey[:, None], obs_pos, REACH)[:, 0], s.prey),
            )

        def body(s, k):
            k_a, k_s = jax.random.split(k)
            a = jax.random.randint(k_a, (batch, env.n_agents), 0, 5)
            _, s, r, term, trunc, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k_s, batch), s, a, params
            )
            return s, (s, r, term, trunc, info["metrics"])

        return jax.lax.scan(body, s, jax.random.split(k_run, steps))[1]

    return jax.jit(fn)


def rollout(env, seed, noise, fixed_obstacles):
    return _rollout_fn(env)(
        jax.random.PRNGKey(seed), make_params(noise=noise), INTERIOR_OBSTACLES, fixed_obstacles
    )


@functools.cache
def noisy_rollout(env):
    """200 random steps at noise 3 (interior obstacles for predator-prey)."""
    return rollout(env, 21, 3.0, True)


def test_episode_flags_and_team_reward(env):
    """Team reward, never terminated, truncated from step 25 on (t counts steps)."""
    states, r, term, trunc, metrics = noisy_rollout(env)
    T, steps = env.max_steps, r.shape[0]
    chex.assert_shape(r, (steps, 64, env.n_agents))
    t = np.asarray(states.t)
    np.testing.assert_array_equal(t, np.broadcast_to(np.arange(1, steps + 1)[:, None], t.shape))
    np.testing.assert_array_equal(r, np.broadcast_to(r[..., :1], r.shape))  # equal across agents
    assert not bool(term.any())
    np.testing.assert_array_equal(trunc, t >= T)
    assert not bool(trunc[T - 2].any()) and bool(trunc[T - 1].all())
    assert set(metrics) == set(env.metric_names)
    if isinstance(env, CooperativeNavigation):
        assert np.all(np.asarray(r) <= 0)
        # landmarks_covered is reported on the final step only
        assert not np.any(np.asarray(metrics["landmarks_covered"][: T - 1]))
        covered = np.asarray(metrics["landmarks_covered"][T - 1])
        assert np.all((covered >= 0) & (covered <= 3))
        assert float(np.asarray(metrics["collisions"]).max()) > 0
        assert np.all(np.asarray(r[..., 0]) <= -np.asarray(metrics["collisions"]) + 1e-6)
    else:
        np.testing.assert_allclose(r[..., 0], metrics["touches"])  # touch_reward 1 per touch
        touches = np.asarray(metrics["touches"])
        assert np.all((touches >= 0) & (touches <= 3)) and touches.max() > 0


def test_observation_and_state_hand_case():
    s = nav_state([[1, 2], [-3, 4], [5, -6]], [[10, 0], [0, 10], [-10, -10]], t=5)
    o = np.asarray(NAV.observe(s))
    # own position, offsets to landmarks 0..2, offsets to the other agents in index order
    np.testing.assert_array_equal(o[1], [-3, 4, 13, -4, 3, 6, -7, -14, 4, -2, 8, -10])
    gs = np.asarray(NAV.global_state(s))
    np.testing.assert_allclose(gs, [1, 2, -3, 4, 5, -6, 10, 0, 0, 10, -10, -10, 0.2])
    s = prey_state(
        [[1, 2], [-3, 4], [5, -6]], [7, 7], [[0, -20], [-20, 0]], prey_velocity=[1.5, -2], t=10
    )
    o = np.asarray(PP.observe(s))
    # own position, prey offset, prey velocity, other predators, obstacles
    np.testing.assert_array_equal(o[2], [5, -6, 2, 13, 1.5, -2, -4, 8, -8, 10, -5, -14, -25, 6])
    gs = np.asarray(PP.global_state(s))
    np.testing.assert_allclose(gs, [1, 2, -3, 4, 5, -6, 7, 7, 1.5, -2, 0, -20, -20, 0, 0.4])


# ----------------------------------------------------------------------------------------------
# Exact equivariance at noise 0
# ----------------------------------------------------------------------------------------------


@functools.cache
def _special_prey_states_fn(env, batch):
    """Predator-prey states with predators next to the prey, against walls and next to obstacles."""

    def fn(key, base):
        k1, k2, k3, k4, k5, k6, k7 = jax.random.split(key, 7)
        n = env.n_agents
        near_prey = base.prey[:, None] + jax.random.uniform(
            k1, (batch, n, 2), minval=-7.0, maxval=7.0
        )
        side = jax.random.choice(k2, jnp.array([-1.0, 1.0]), (batch, n, 2))
        wall = jnp.where(
            jax.random.bernoulli(k3, 0.5, (batch, n, 2)),
            side * (LIM - jax.random.uniform(k4, (batch, n, 2), maxval=4.0)),
            base.agents,
        )
        j = jax.random.randint(k5, (batch, n), 0, env.n_obstacles)
        ang = jax.random.uniform(k6, (batch, n), maxval=2 * jnp.pi)
        rad = REACH + jax.random.uniform(k7, (batch, n), minval=-1.0, maxval=5.0)
        centre = jnp.take_along_axis(base.obstacles, j[..., None], axis=1)
        near_obst = centre + rad[..., None] * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)
        prey_near_obst = base.obstacles[:, 0] + (REACH + 2.0) * jnp.stack(
            [jnp.cos(ang[:, 0]), jnp.sin(ang[:, 0])], -1
        )
        parts = [
            base.replace(agents=jnp.clip(near_prey, -LIM, LIM)),
            base.replace(agents=wall, prey=jnp.clip(base.prey, -LIM, LIM)),
            base.replace(
                agents=jnp.clip(near_obst, -LIM, LIM), prey=jnp.clip(prey_near_obst, -LIM, LIM)
            ),
        ]
        return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *parts)

    return jax.jit(fn)


@functools.cache
def equivariance_states(env):
    """States reached after 1, 3, 6 and 12 noisy random steps (random times), plus, for
    predator-prey, variants with predators next to the prey, at walls and next to obstacles."""
    states = rollout(env, 11, 1.0, False)[0]
    base = jax.tree_util.tree_map(
        lambda x: x[jnp.array([0, 2, 5, 11])].reshape((-1,) + x.shape[2:]), states
    )
    base = base.replace(
        t=jax.random.randint(jax.random.PRNGKey(12), base.t.shape, 0, env.max_steps).astype(
            jnp.int32
        )
    )
    if isinstance(env, PredatorPrey):
        special = _special_prey_states_fn(env, base.t.shape[0])(jax.random.PRNGKey(13), base)
        base = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), base, special)
    return base


def element(G, g):
    """Element ``g`` of ``G`` as a one-element ``Group`` (every element of every group then shares
    one compiled function)."""
    one = lambda x: x[g : g + 1]  # noqa: E731
    return G.replace(
        vec=one(G.vec),
        obs=one(G.obs),
        state=one(G.state),
        action=one(G.action),
        inverse=jnp.zeros(1, jnp.int32),
        table=jnp.zeros((1, 1), jnp.int32),
        names=("g",),
    )


@functools.cache
def _equivariance_fn(env):
    def one(key, s, a, Gg):
        out = env.step(key, s, a, P0)
        out_g = env.step(key, env.transform_state(s, Gg, 0), Gg.action_perm[0][a], P0)
        return (
            out,
            out_g,
            env.global_state(env.transform_state(out[1], Gg, 0)),
            env.global_state(out[1]),
        )

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None)))


@pytest.mark.parametrize("group", ["c4", "d4"])
def test_step_equivariant_exactly_at_noise_zero(env, group):
    G = env.group(group)
    assert G.size == {"c4": 4, "d4": 8}[group]
    states = equivariance_states(env)
    B = states.t.shape[0]
    actions = jax.random.randint(jax.random.PRNGKey(14), (B, env.n_agents), 0, 5)
    keys = jax.random.split(jax.random.PRNGKey(15), B)
    run = _equivariance_fn(env)
    for g in range(G.size):
        (
            (obs, s1, r, term, trunc, info),
            (obs_g, s1_g, r_g, term_g, trunc_g, info_g),
            moved,
            plain,
        ) = run(keys, states, actions, element(G, g))
        gs_g = jax.vmap(env.global_state)(s1_g)
        np.testing.assert_allclose(gs_g, moved, atol=1e-4, err_msg=f"g={G.names[g]}")
        np.testing.assert_allclose(obs_g, obs @ G.obs[g].T, atol=1e-4, err_msg=f"g={G.names[g]}")
        np.testing.assert_allclose(r_g, r, atol=1e-4, err_msg=f"g={G.names[g]}")
        np.testing.assert_array_equal(term_g, term)
        np.testing.assert_array_equal(trunc_g, trunc)
        for k in env.metric_names:
            np.testing.assert_allclose(
                info_g["metrics"][k], info["metrics"][k], atol=1e-4, err_msg=f"{k} g={g}"
            )
        # transform_state agrees with the group's global-state matrices
        np.testing.assert_allclose(moved, plain @ G.state[g].T, atol=1e-4)
        if g > 0:
            assert not np.allclose(gs_g, plain)
    # the batch exercises the rules whose symmetry is at stake
    assert bool(trunc.any()) and not bool(trunc.all())
    assert np.isclose(np.abs(np.asarray(s1.agents)), LIM, atol=1e-5).any()  # wall clipping
    if isinstance(env, CooperativeNavigation):
        assert float(info["metrics"]["collisions"].max()) > 0
        assert float(info["metrics"]["landmarks_covered"].max()) > 0
    else:
        assert float(info["metrics"]["touches"].max()) >= 2
        d = np.linalg.norm(
            np.asarray(s1.agents)[:, :, None] - np.asarray(states.obstacles)[:, None], axis=-1
        )
        assert np.isclose(d, REACH, atol=1e-4).sum() > 10  # predators pushed onto an obstacle rim


# ----------------------------------------------------------------------------------------------
# Ground noise
# ----------------------------------------------------------------------------------------------

N_KEYS = 4000


def _assert_mean_var(x, mean, var, what, z=5.0):
    """Per-column sample mean and variance of ``x [n, k]`` against ``mean`` and
    ``var`` within z s.e."""
    n = x.shape[0]
    m, v = x.mean(axis=0), x.var(axis=0, ddof=1)
    se_m, se_v = np.sqrt(var / n), var * np.sqrt(2.0 / (n - 1))
    assert np.all(np.abs(m - mean) < z * se_m), f"{what}: mean {m} != {mean} (s.e. {se_m:.3g})"
    assert np.all(np.abs(v - var) < z * se_v), f"{what}: variance {v} != {var} (s.e. {se_v:.3g})"


NAV_CENTRE = nav_state([[-8, 0], [8, 0], [0, 8]], [[-15, -15], [0, 15], [15, -5]])
# one predator to the west of the prey, far from walls and obstacles
PP1 = core.make("predator_prey", n_agents=1)
PP1_STATE = prey_state([[-15, 0]], [0, 0], FAR_OBSTACLES)


@functools.cache
def _stay_fn(env):
    def one(key, state, params):
        _, s1, *_ = env.step(key, state, jnp.zeros((env.n_agents,), jnp.int32), params)
        out = {"agents": s1.agents - state.agents}
        if isinstance(env, PredatorPrey):
            out["prey"] = s1.prey - state.prey
            out["prey_velocity"] = s1.prey_velocity
        return out

    return jax.jit(jax.vmap(one, in_axes=(0, None, None)))


def test_box_muller_draws_are_standard_normal():
    """The ground noise's sampler: standard normal by Kolmogorov-Smirnov, independent halves
    (the cosine and sine draws of one pair), any shape (odd sizes drop the last sine)."""
    from scipy import stats

    from envs.mpe import gaussian

    z = np.asarray(jax.jit(lambda k: gaussian(k, (100_001,)))(jax.random.PRNGKey(0)))
    assert z.shape == (100_001,) and np.isfinite(z).all()
    assert stats.kstest(z, "norm").pvalue > 1e-3
    half = len(z) // 2
    assert abs(np.corrcoef(z[:half], z[half : 2 * half])[0, 1]) < 5 / np.sqrt(half)
    assert gaussian(jax.random.PRNGKey(1), (3, 2)).shape == (3, 2)


def test_grid_points_are_uniform_and_symmetric():
    """Reset positions: both coordinates of a point from one word, uniform on 2^16 levels per axis
    in (-1, 1) (Kolmogorov-Smirnov), coordinates uncorrelated, and the level set closed under
    negation (so every D4 image of a draw is a draw of the same probability)."""
    from scipy import stats

    from envs.mpe import grid_points

    p = np.asarray(jax.jit(lambda k: grid_points(k, 50_000))(jax.random.PRNGKey(0)))
    assert p.shape == (50_000, 2) and p.dtype == np.float32
    assert np.abs(p).max() < 1.0
    for axis in range(2):
        assert stats.kstest(p[:, axis], "uniform", args=(-1, 2)).pvalue > 1e-3
    assert abs(np.corrcoef(p[:, 0], p[:, 1])[0, 1]) < 5 / np.sqrt(len(p))
    levels = (p + 1.0) * 32768.0 - 0.5  # whole numbers 0 .. 65535
    np.testing.assert_array_equal(levels, np.round(levels))
    np.testing.assert_array_equal(-p, (65535 - levels + 0.5) / 32768.0 - 1.0)


@pytest.mark.parametrize("m", [1.0, 2.0])
def test_noise_intensity_sets_mean_and_variance(m):
    keys = jax.random.split(jax.random.PRNGKey(int(m)), N_KEYS)
    d = np.asarray(_stay_fn(NAV)(keys, NAV_CENTRE, make_params(noise=m))["agents"])
    for i in range(3):
        _assert_mean_var(d[:, i], m, m, f"agent {i}")
    # coordinates and agents get independent noise
    flat = d.reshape(N_KEYS, -1)
    corr = np.corrcoef(flat.T)[np.triu_indices(6, 1)]
    assert np.all(np.abs(corr) < 5 / np.sqrt(N_KEYS)), corr
    # the prey: its displacement minus the deterministic escape move (+x by prey_speed) is noise
    out = _stay_fn(PP1)(keys, PP1_STATE, make_params(noise=m))
    prey = np.asarray(out["prey"]) - np.array([PP1.prey_speed, 0.0])
    _assert_mean_var(prey, m, m, "prey")
    np.testing.assert_allclose(out["prey_velocity"], out["prey"], atol=1e-5)
    pred = np.asarray(out["agents"])[:, 0]
    _assert_mean_var(pred, m, m, "predator")
    # the prey's noise is independent of the predators'
    assert abs(np.corrcoef(pred[:, 0], prey[:, 0])[0, 1]) < 5 / np.sqrt(N_KEYS)


def test_noise_roughness_only_and_zero_noise():
    keys = jax.random.split(jax.random.PRNGKey(5), N_KEYS)
    rough = make_params(noise=0, noise_mean=0, noise_var=2)
    assert float(rough.noise_mean) == 0.0 and float(rough.noise_var) == 2.0
    d = np.asarray(_stay_fn(NAV)(keys, NAV_CENTRE, rough)["agents"])
    for i in range(3):
        _assert_mean_var(d[:, i], 0.0, 2.0, f"agent {i}")
    prey = np.asarray(_stay_fn(PP1)(keys, PP1_STATE, rough)["prey"]) - np.array(
        [PP1.prey_speed, 0.0]
    )
    _assert_mean_var(prey, 0.0, 2.0, "prey")
    # noise 0: staying is exactly staying, and the prey's move is exactly the escape move
    d = _stay_fn(NAV)(keys[:64], NAV_CENTRE, make_params(noise=0))
    np.testing.assert_array_equal(d["agents"], 0.0)
    d = _stay_fn(PP1)(keys[:64], PP1_STATE, make_params(noise=0))
    np.testing.assert_array_equal(d["agents"], 0.0)
    np.testing.assert_allclose(
        d["prey"], np.broadcast_to([PP1.prey_speed, 0.0], (64, 2)), atol=1e-5
    )
    # one intensity sets both parts; each part can be set apart
    p = make_params(noise=3)
    assert float(p.noise_mean) == 3.0 and float(p.noise_var) == 3.0
    p = make_params(noise=3, noise_var=0.5)
    assert float(p.noise_mean) == 3.0 and float(p.noise_var) == 0.5
    assert float(core.make("predator_prey", noise=1.5).default_params().noise_var) == 1.5


SYM_STATES = {
    CooperativeNavigation: (NAV_CENTRE, acts(UP, RIGHT, STAY)),
    PredatorPrey: (
        prey_state([[-10, -3], [3, 10], [12, -8]], [0, 0], FAR_OBSTACLES),
        acts(UP, LEFT, STAY),
    ),
}


@functools.cache
def _mapped_back_fn(env):
    """Next positions from ``g . s`` (acting ``K_g a``), mapped back by ``g^-1`` into
    the frame of ``s``."""
    G = env.group("d4")
    s, a = SYM_STATES[type(env)]

    def one(key, g, params):
        _, s1, *_ = env.step(key, env.transform_state(s, G, g), G.action_perm[g][a], params)
        back = env.transform_state(s1, G, G.inverse[g])
        pos = back.agents
        if isinstance(env, PredatorPrey):
            pos = jnp.concatenate([pos, back.prey[None]])
        return pos

    return jax.jit(jax.vmap(one, in_axes=(0, None, None)))


def test_zero_mean_noise_keeps_transitions_symmetric(env):
    G = env.group("d4")
    fn = _mapped_back_fn(env)
    s, a = SYM_STATES[type(env)]
    rough = make_params(noise=0, noise_mean=0, noise_var=2)
    ref = np.asarray(fn(jax.random.split(jax.random.PRNGKey(100), N_KEYS), 0, rough))
    if isinstance(env, CooperativeNavigation):  # the mean move is the action's displacement
        np.testing.assert_allclose(
            ref.mean(0), np.asarray(s.agents) + 5.0 * np.array([[0, 1], [1, 0], [0, 0]]), atol=0.15
        )
    se_diff = np.sqrt(2 * 2.0 / N_KEYS)  # s.e. of a difference of two independent means
    for g in range(1, G.size):
        pos = np.asarray(fn(jax.random.split(jax.random.PRNGKey(100 + g), N_KEYS), g, rough))
        diff = pos.mean(0) - ref.mean(0)
        assert np.all(np.abs(diff) < 5 * se_diff), f"g={G.names[g]}: {diff}"
        se_var_diff = np.sqrt(2) * 2.0 * np.sqrt(2 / (N_KEYS - 1))
        assert np.all(np.abs(pos.var(0, ddof=1) - ref.var(0, ddof=1)) < 5 * se_var_diff), (
            f"g={G.names[g]}"
        )

    # a slope (mean 2 on each coordinate) is not symmetric: after a quarter turn it pushes (m, m)
    # in the turned frame, which is (m, -m) mapped back: the mean differs by (0, -2m)
    slope = make_params(noise=2.0)
    ref = np.asarray(fn(jax.random.split(jax.random.PRNGKey(200), N_KEYS), 0, slope))
    r90 = np.asarray(fn(jax.random.split(jax.random.PRNGKey(201), N_KEYS), 1, slope))
    assert G.names[1] == "r90"
    diff = r90.mean(0) - ref.mean(0)
    assert np.all(np.abs(diff[:, 1]) > 10 * se_diff), diff
    np.testing.assert_allclose(diff, np.broadcast_to([0.0, -4.0], diff.shape), atol=5 * se_diff)


# ----------------------------------------------------------------------------------------------
# Walls
# ----------------------------------------------------------------------------------------------


def test_wall_hand_cases():
    G = NAV.group("d4")
    step = jstep(NAV)
    landmarks = [[-15, -15], [0, 15], [15, -5]]
    s = nav_state([[LIM - 1, 0], [-LIM + 1, 3], [4, -LIM + 2]], landmarks)
    _, s1, *_ = step(jax.random.PRNGKey(0), s, acts(RIGHT, LEFT, DOWN), P0)
    np.testing.assert_array_equal(s1.agents, [[LIM, 0], [-LIM, 3], [4, -LIM]])
    # the rotated case: top wall, moving up
    s = nav_state([[0, LIM - 1], [-3, -LIM + 1], [LIM - 2, 4]], landmarks)
    _, s1, *_ = step(jax.random.PRNGKey(0), s, acts(UP, DOWN, RIGHT), P0)
    np.testing.assert_array_equal(s1.agents, [[0, LIM], [-3, -LIM], [LIM, 4]])
    # the same through the group: r90 maps (x, y) -> (-y, x) and right -> up
    assert int(G.action_perm[1][RIGHT]) == UP
    s = nav_state([[LIM - 1, 0], [0, 0], [5, 5]], landmarks)
    rs = NAV.transform_state(s, G, 1)
    np.testing.assert_array_equal(rs.agents[0], [0, LIM - 1])
    _, s1, *_ = step(jax.random.PRNGKey(0), rs, G.action_perm[1][acts(RIGHT, STAY, STAY)], P0)
    np.testing.assert_allclose(s1.agents[0], [0, LIM])
    # the prey is clipped by the walls too (it escapes east from a predator to its west)
    s = prey_state([[LIM - 10, 0], [LIM - 10, 0], [LIM - 10, 0]], [LIM - 2, 0], FAR_OBSTACLES)
    _, s1, *_ = jstep(PP)(jax.random.PRNGKey(0), s, acts(STAY, STAY, STAY), P0)
    np.testing.assert_allclose(s1.prey, [PP.half_width - PP.prey_radius, 0])
    np.testing.assert_allclose(s1.prey_velocity, [2, 0])


@HYP
@given(x=st.floats(LIM - 7, LIM), y=st.floats(-20, 20), g=st.integers(0, 7))
def test_wall_clipping_property(x, y, g):
    """From R_g (x, y) moving R_g (right), an agent ends at R_g (min(x + 5, lim), y)."""
    G = NAV.group("d4")
    R = np.asarray(G.vec[g])
    agents = np.array([[x, y], [-10, -10], [-10, 10]], np.float32)
    s = nav_state(agents @ R.T, [[-15, -15], [0, 15], [15, -5]])
    a = G.action_perm[g][acts(RIGHT, STAY, STAY)]
    _, s1, *_ = jstep(NAV)(jax.random.PRNGKey(0), s, a, P0)
    expected = np.array([min(np.float32(x) + 5, LIM), np.float32(y)]) @ R.T
    np.testing.assert_allclose(s1.agents[0], expected, atol=1e-5)
    np.testing.assert_allclose(s1.agents[1:], agents[1:] @ R.T)


def _assert_in_arena(states):
    assert float(jnp.abs(states.agents).max()) <= LIM + 1e-5
    if isinstance(states, PreyState):
        assert float(jnp.abs(states.prey).max()) <= PP.half_width - PP.prey_radius + 1e-5


def _assert_out_of_obstacles(states):
    d = jnp.linalg.norm(states.agents[..., :, None, :] - states.obstacles[..., None, :, :], axis=-1)
    assert float(d.min()) >= REACH - 1e-4, float(d.min())
    dp = jnp.linalg.norm(states.prey[..., None, :] - states.obstacles, axis=-1)
    assert float(dp.min()) >= PP.obstacle_radius + PP.prey_radius - 1e-4, float(dp.min())


def test_rollout_stays_in_arena_and_out_of_obstacles(env):
    states = noisy_rollout(env)[0]
    chex.assert_shape(states.agents, (200, 64, env.n_agents, 2))
    _assert_in_arena(states)
    # noise 3 is a slope of 3 per coordinate: the particles pile up against the top and right walls
    assert np.isclose(np.asarray(states.agents), LIM).mean() > 0.3
    if isinstance(env, PredatorPrey):
        np.testing.assert_array_equal(
            states.obstacles, np.broadcast_to(INTERIOR_OBSTACLES, states.obstacles.shape)
        )
        _assert_out_of_obstacles(states)


# ----------------------------------------------------------------------------------------------
# Obstacles (predator-prey)
# ----------------------------------------------------------------------------------------------


def test_obstacle_hand_cases():
    step = jstep(PP)
    # predator 0 moves right from (-8, 10) into the obstacle at (0, 10): it ends on the west rim
    s = prey_state([[-8, 10], [-20, -20], [20, -20]], [0, -10], [[0, 10], [15, 15]])
    _, s1, *_ = step(jax.random.PRNGKey(0), s, acts(RIGHT, STAY, STAY), P0)
    np.testing.assert_allclose(s1.agents[0], [-REACH, 10], atol=1e-5)
    np.testing.assert_allclose(s1.agents[1:], s.agents[1:])
    # the prey escapes east from (0, 0) into the obstacle at (8, 0): it is pushed back to its rim
    s = prey_state([[-10, 0], [-10, 0], [-10, 0]], [0, 0], [[8, 0], [-15, 15]])
    _, s1, *_ = step(jax.random.PRNGKey(0), s, acts(STAY, STAY, STAY), P0)
    np.testing.assert_allclose(s1.prey, [8 - (PP.obstacle_radius + PP.prey_radius), 0], atol=1e-5)
    np.testing.assert_allclose(s1.prey_velocity, [1.5, 0], atol=1e-5)


@HYP
@given(angle=st.floats(0, 2 * np.pi), depth=st.floats(0.5, REACH - 0.05), a=st.integers(1, 4))
def test_obstacle_rim_property(angle, depth, a):
    """A predator that lands ``depth`` from an obstacle centre ends ``REACH`` from
    it, on the same ray."""
    centre = np.array([0.0, 10.0], np.float32)
    u = np.array([np.cos(angle), np.sin(angle)], np.float32)
    move = PP.step_size * np.asarray([[0, 1], [0, -1], [-1, 0], [1, 0]], np.float32)[a - 1]
    start = centre + depth * u - move
    s = prey_state([start, [-20, -20], [20, -20]], [0, -12], [centre, [15, -5]])
    _, s1, *_ = jstep(PP)(jax.random.PRNGKey(0), s, acts(a, STAY, STAY), P0)
    np.testing.assert_allclose(s1.agents[0], centre + REACH * u, atol=1e-4)
    assert np.linalg.norm(np.asarray(s1.agents[0]) - centre) == pytest.approx(REACH, abs=1e-4)


def test_reset_layouts_keep_push_outs_valid():
    """Obstacles are drawn far enough from the walls and from each other that a push onto one rim
    stays in the arena and out of the other obstacle (hand-built layouts may break this)."""
    keys = jax.random.split(jax.random.PRNGKey(5), 2000)
    _, states = jax.jit(jax.vmap(PP.reset, in_axes=(0, None)))(keys, P0)
    assert float(jnp.abs(states.obstacles).max()) <= PP.obstacle_limit + 1e-5
    sep = jnp.linalg.norm(states.obstacles[:, 0] - states.obstacles[:, 1], axis=-1)
    assert (
        float(sep.min()) >= 2 * (PP.obstacle_radius + max(PP.agent_radius, PP.prey_radius)) - 1e-4
    )
    d = jnp.linalg.norm(states.agents[:, :, None] - states.obstacles[:, None], axis=-1)
    assert float(d.min()) >= REACH - 1e-4
    assert float(jnp.abs(states.agents).max()) <= LIM + 1e-5


def test_random_layout_rollout_stays_in_arena_and_out_of_obstacles():
    states = rollout(PP, 22, 3.0, False)[0]
    bad = ~(jnp.abs(states.agents) <= LIM + 1e-5).all((-1, -2))
    d = jnp.linalg.norm(states.agents[..., :, None, :] - states.obstacles[..., None, :, :], axis=-1)
    bad |= (d < REACH - 1e-4).any((-1, -2))
    assert not bool(bad.any()), (
        f"{float(bad.mean()):.1%} of states have a predator out of the arena or in an obstacle"
    )


# ----------------------------------------------------------------------------------------------
# Hand-built rewards and metrics
# ----------------------------------------------------------------------------------------------

LANDMARKS = [[-15, -15], [0, 15], [15, -5]]


def test_navigation_rewards_and_metrics():
    step = jstep(NAV)
    three = acts(STAY, STAY, STAY)
    # every landmark covered exactly, no collision: reward exactly 0
    _, s1, r, term, trunc, info = step(
        jax.random.PRNGKey(0), nav_state(LANDMARKS, LANDMARKS), three, P0
    )
    np.testing.assert_array_equal(r, [0, 0, 0])
    assert float(info["metrics"]["collisions"]) == 0
    assert float(info["metrics"]["landmarks_covered"]) == 0  # not the last step
    assert not bool(trunc) and not bool(term)
    # the last step (t = 24 before it) reports all 3 covered, and truncates
    _, _, r, term, trunc, info = step(
        jax.random.PRNGKey(0), nav_state(LANDMARKS, LANDMARKS, t=24), three, P0
    )
    assert float(info["metrics"]["landmarks_covered"]) == 3
    assert bool(trunc) and not bool(term)
    np.testing.assert_array_equal(r, [0, 0, 0])
    # one landmark 10 units from its nearest agent, the others covered: reward -10 / 10 = -1
    _, _, r, *_ = step(
        jax.random.PRNGKey(0), nav_state([[-15, -15], [0, 15], [5, -5]], LANDMARKS), three, P0
    )
    np.testing.assert_allclose(r, [-1.0] * 3, rtol=1e-6)
    # ... which an agent walking 5 units towards it halves; 5 away is not covered (< cover_radius)
    _, _, r, _, _, info = step(
        jax.random.PRNGKey(0),
        nav_state([[-15, -15], [0, 15], [5, -5]], LANDMARKS, t=24),
        acts(STAY, STAY, RIGHT),
        P0,
    )
    np.testing.assert_allclose(r, [-0.5] * 3, rtol=1e-6)
    assert float(info["metrics"]["landmarks_covered"]) == 2
    # agents 0 and 1 overlap (3 apart < 2 * 2.5): one collision; the landmark (15, -5) is 13 from
    # agent 1 at (3, 0), the others are covered: reward -13/10 - 1
    _, _, r, _, _, info = step(
        jax.random.PRNGKey(0),
        nav_state([[0, 0], [3, 0], [-15, -15]], [[0, 0], [-15, -15], [15, -5]]),
        three,
        P0,
    )
    assert float(info["metrics"]["collisions"]) == 1
    np.testing.assert_allclose(r, [-2.3] * 3, rtol=1e-6)
    # three agents on one spot: three colliding pairs
    _, _, r, _, _, info = step(
        jax.random.PRNGKey(0), nav_state([[0, 0]] * 3, [[0, 0]] * 3), three, P0
    )
    assert float(info["metrics"]["collisions"]) == 3
    np.testing.assert_allclose(r, [-3.0] * 3)
    # exactly 2 radii apart is not a collision
    _, _, _, _, _, info = step(
        jax.random.PRNGKey(0), nav_state([[0, 0], [5, 0], [-15, -15]], LANDMARKS), three, P0
    )
    assert float(info["metrics"]["collisions"]) == 0


def test_predator_prey_touch_reward():
    step = jstep(PP)
    c = LIM
    # prey in the top-right corner; predators west and south of it close in; the prey's escape
    # (+1, +1) is clipped by the corner, so after the step both predators are 2 from it
    s = prey_state([[c - 7, c], [c, c - 7], [-20, -20]], [c, c], [[-10, 10], [10, -10]])
    _, s1, r, term, trunc, info = step(jax.random.PRNGKey(0), s, acts(RIGHT, UP, STAY), P0)
    np.testing.assert_allclose(s1.prey, [c, c])
    np.testing.assert_allclose(s1.prey_velocity, [0, 0], atol=1e-6)
    np.testing.assert_array_equal(r, [2, 2, 2])
    assert float(info["metrics"]["touches"]) == 2
    assert not bool(term) and not bool(trunc)
    # predators that stay 7 away do not touch (7 > 2.5 + 2.5)
    _, _, r, _, _, info = step(jax.random.PRNGKey(0), s, acts(STAY, STAY, STAY), P0)
    np.testing.assert_array_equal(r, [0, 0, 0])
    assert float(info["metrics"]["touches"]) == 0


def test_prey_escape_heuristic():
    # one predator to the west, far from walls: the prey moves +x by prey_speed
    _, s1, *_ = jstep(PP1)(jax.random.PRNGKey(0), PP1_STATE, acts(STAY), P0)
    np.testing.assert_allclose(s1.prey, [PP1.prey_speed, 0], atol=1e-6)
    assert PP1.prey_speed == 6.5
    np.testing.assert_allclose(s1.prey_velocity, [6.5, 0], atol=1e-6)
    # predators placed symmetrically around it: the escape direction is zero, the prey stays
    pp2 = core.make("predator_prey", n_agents=2)
    _, s1, *_ = jax.jit(pp2.step)(
        jax.random.PRNGKey(0),
        prey_state([[-10, 3], [10, 3]], [0, 3], FAR_OBSTACLES),
        acts(0, 0),
        P0,
    )
    np.testing.assert_array_equal(s1.prey, [0, 3])
    np.testing.assert_array_equal(s1.prey_velocity, [0, 0])
    square = jnp.asarray([[-7.0, 0], [7, 0], [0, -7], [0, 7]])
    np.testing.assert_array_equal(PP.escape_direction(jnp.zeros(2), square), [0, 0])
    # the nearest predator weighs most: 5 west and 10 south give (1/5, 1/10) -> (2, 1) / sqrt 5
    _, s1, *_ = jstep(PP)(
        jax.random.PRNGKey(0),
        prey_state([[-5, 0], [0, -10], [0, -10]], [0, 0], FAR_OBSTACLES),
        acts(0, 0, 0),
        P0,
    )
    # two predators 10 south weigh 2 * 1/10 = 1/5: direction (1, 1) / sqrt 2
    np.testing.assert_allclose(s1.prey, 6.5 * np.array([1, 1]) / np.sqrt(2), atol=1e-5)
    d = PP.escape_direction(jnp.zeros(2), jnp.asarray([[-5.0, 0], [0, -10], [20, 20]]))
    v = np.array([1 / 5, 1 / 10]) + np.array([-20, -20]) / 800
    np.testing.assert_allclose(d, v / np.linalg.norm(v), atol=1e-6)
    # moves are simultaneous: the prey flees from where the predators were, (-3, -4), not from
    # where the predator moves to, (-3, 1)
    _, s1, *_ = jstep(PP1)(
        jax.random.PRNGKey(0), prey_state([[-3, -4]], [0, 0], FAR_OBSTACLES), acts(UP), P0
    )
    np.testing.assert_allclose(s1.prey, [3.9, 5.2], atol=1e-5)


@functools.cache
def _autoreset_episode_fn(env):
    wrapped = core.AutoReset(env)

    def fn(state, policy):
        s = core.AutoResetState(state, wrapped._zero_stats())

        def body(s, xs):
            k, a = xs
            _, s, r, _, _, info = wrapped.step(k, s, a, P0)
            return s, (r, info["done"], info["episode"])

        keys = jax.random.split(jax.random.PRNGKey(0), policy.shape[0])
        return jax.lax.scan(body, s, (keys, policy))

    return jax.jit(fn)


def test_episode_metrics_through_autoreset():
    T = NAV.max_steps
    # navigation: agents 0 and 1 sit on two close landmarks (3 apart: colliding every step); agent
    # 2 starts 10 east of the third landmark and walks left twice, then stays
    policy = np.zeros((T + 2, 3), np.int32)
    policy[:2, 2] = LEFT
    s = nav_state([[0, 0], [3, 0], [25 - 2.5 - 2.5, -10]], [[0, 0], [3, 0], [10, -10]])
    s_end, (r, done, ep) = _autoreset_episode_fn(NAV)(s, jnp.asarray(policy))
    np.testing.assert_array_equal(done, np.arange(T + 2) == T - 1)
    # per step: -1 collision; nearest distance to the third landmark 5 after step 1, then 0
    np.testing.assert_allclose(r[:T, 0], [-1.5] + [-1.0] * (T - 1), rtol=1e-6)
    assert int(ep.episode_length[T - 1]) == T
    assert float(ep.metrics["collisions"][T - 1]) == T
    assert float(ep.metrics["landmarks_covered"][T - 1]) == 3  # the final step's count, summed once
    np.testing.assert_allclose(ep.episode_return[T - 1], r[:T].mean(-1).sum(), rtol=1e-6)
    np.testing.assert_allclose(ep.episode_return[T - 1], -25.5, rtol=1e-6)
    # after the reset a new episode starts from zero
    assert int(ep.episode_length[T]) == 1 and int(s_end.stats.episode_length) == 2
    assert float(ep.metrics["landmarks_covered"][T]) == 0

    # predator-prey: two predators touching the cornered prey for the whole episode, one far away
    c = LIM
    s = prey_state([[c - 2, c], [c, c - 2], [-20, -20]], [c, c], [[-10, 10], [10, -10]])
    policy = np.zeros((T, 3), np.int32)
    policy[::2, 2] = RIGHT  # the far predator wanders, and never reaches the prey
    _, (r, done, ep) = _autoreset_episode_fn(PP)(s, jnp.asarray(policy))
    np.testing.assert_array_equal(done, np.arange(T) == T - 1)
    np.testing.assert_array_equal(r[:, 0], 2.0)
    assert float(ep.metrics["touches"][-1]) == 2 * T
    np.testing.assert_allclose(ep.episode_return[-1], r.mean(-1).sum())
    assert int(ep.episode_length[-1]) == T


# ----------------------------------------------------------------------------------------------
# Bad input
# ----------------------------------------------------------------------------------------------


def test_registry_and_bad_inputs():
    assert {"cooperative_navigation", "predator_prey"} <= set(core.registered())
    e = core.make("cooperative_navigation", n_agents=4, n_landmarks=2, max_steps=10, group="c4")
    assert isinstance(e, CooperativeNavigation) and (e.n_agents, e.n_landmarks, e.max_steps) == (
        4,
        2,
        10,
    )
    assert e.group().size == 4 and e.obs_dim == 2 + 2 * (2 + 3)
    e = core.make("predator_prey", n_obstacles=3, noise=1.0, noise_mean=0.0)
    assert isinstance(e, PredatorPrey) and e.n_obstacles == 3
    assert (
        float(e.default_params().noise_mean) == 0.0 and float(e.default_params().noise_var) == 1.0
    )
    with pytest.raises(ValueError, match=r"MPE noise intensity must be >= 0, got -1"):
        make_params(noise=-1)
    with pytest.raises(ValueError, match=r"MPE noise intensity must be >= 0, got -0.5"):
        core.make("predator_prey", noise=-0.5)
    with pytest.raises(ValueError, match=r"MPE noise variance must be >= 0, got -2"):
        make_params(noise=1, noise_var=-2)
    with pytest.raises(ValueError, match=r"noise variance must be >= 0"):
        core.make("cooperative_navigation", noise_var=-1)
    with pytest.raises(ValueError, match=r"unknown group 'c3': choose one of trivial, c2, c4, d4"):
        core.make("cooperative_navigation", group="c3")
    with pytest.raises(ValueError, match=r"unknown group 'hex'"):
        core.make("predator_prey", group="hex")
    with pytest.raises(
        ValueError,
        match=r"env 'cooperative_navigation' has no option bogus: its options are .*noise",
    ):
        core.make("cooperative_navigation", bogus=1)
    with pytest.raises(ValueError, match=r"n_agents must be >= 1, got 0"):
        core.make("predator_prey", n_agents=0)
    with pytest.raises(ValueError, match=r"max_steps must be >= 1"):
        core.make("cooperative_navigation", max_steps=0)


# ----------------------------------------------------------------------------------------------
# Tiny-budget learning
# ----------------------------------------------------------------------------------------------

# (budget in env steps, margin over the random policy's mean episode return) for PSE-MAPPO, seed 0.
# Measured (mean return of the last 3 updates; several seeds, two revisions of train/mappo.py), with
# the random policy at -112.7 (navigation) and 0.44 touches (predator-prey):
#   navigation     8k: -98.0 -101.5 -100.7 |
#                 12k: -85.1 -87.9 -92.2 -91.0 -92.0 -90.5 -91.5 -88.4 -91.7
#   predator-prey  12k: 5.5 7.3 6.9 13.9 4.0 | 16k: 15.9 16.7 21.7 29.0 15.8 4.9 21.3 16.4 16.2
#                  24k: 27.5 34.3 37.2 34.7 (touches take off between 8k and 16k; 24k is past it)
LEARN = {
    # one drawn image per sample (pse.images=1): at 12k env steps 4 seeds gained only 6.1-7.4 over
    # the random policy (every image: 12.8-16.1), at 16k 13.0-17.4
    "cooperative_navigation": (16_000, 10.0),
    "predator_prey": (24_000, 5.0),  # threshold 5.4 touches; every measured run clears it by >= 22
}


# -m slow: the default suite's learning checks are MAPPO-PSE on wildlife (tests/test_mappo.py) and
# on continuous navigation (tests/test_continuous.py); the sweeps (results/sweeps/navigation,
# predator-prey) are the record of learning on these tasks
@pytest.mark.parametrize(
    "name",
    [
        pytest.param("cooperative_navigation", marks=pytest.mark.slow),
        pytest.param("predator_prey", marks=pytest.mark.slow),
    ],
)
def test_pse_mappo_learns_on_a_tiny_budget(name):
    env = core.make(name)
    budget, margin = LEARN[name]
    cfg = MAPPOConfig(
        total_steps=budget, num_envs=8, rollout_len=100, pse=PSEConfig(mode="pse", weight=0.1)
    )
    _, metrics = jax.jit(make_train(cfg, env))(jax.random.PRNGKey(0))
    chex.assert_shape(metrics["episode_return"], (cfg.num_updates,))
    rand = jax.jit(lambda k: random_policy_metrics(env, env.default_params(), k))(
        jax.random.PRNGKey(3)
    )
    final = float(np.mean(metrics["episode_return"][-3:]))
    assert np.isfinite(final)
    if name == "predator_prey":  # the return counts touches (touch_reward 1)
        np.testing.assert_allclose(metrics["touches"], metrics["episode_return"], rtol=1e-5)
    assert final > float(rand["episode_return"]) + margin, (final, float(rand["episode_return"]))
