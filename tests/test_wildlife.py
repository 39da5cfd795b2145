"""The wildlife-monitoring env: API, exact and distributional C4 equivariance, noise, hand cases."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import core
from envs.wildlife import (
    WildlifeMonitoring,
    WildlifeState,
    distinct_cells,
    make_params,
    make_wildlife,
)

STAY, UP, RIGHT, DOWN, LEFT = range(5)


@pytest.fixture(scope="module")
def env():
    return WildlifeMonitoring()  # 7x7, 3 agents, max_steps 100, drift slip, noise 0


@pytest.fixture(scope="module")
def step(env):
    return jax.jit(env.step)


@pytest.fixture(scope="module")
def det_params(env):
    return env.default_params().replace(poacher_move_prob=jnp.float32(0.0))


def make_state(agents, poacher, t=0):
    return WildlifeState(
        agents=jnp.asarray(agents, jnp.int32),
        poacher=jnp.asarray(poacher, jnp.int32),
        t=jnp.asarray(t, jnp.int32),
    )


@functools.cache
def _batch_fn(env, batch):
    def fn(key):
        k_reset, k_t, k_a = jax.random.split(key, 3)
        _, states = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(k_reset, batch), env.default_params()
        )
        states = states.replace(
            t=jax.random.randint(k_t, (batch,), 0, env.max_steps).astype(jnp.int32)
        )
        actions = jax.random.randint(k_a, (batch, env.n_agents), 0, 5)
        return states, actions

    return jax.jit(fn)


def random_batch(env, key, batch):
    """Random reset states with a random time step, and random actions."""
    return _batch_fn(env, batch)(key)


# ----------------------------------------------------------------------------------------------
# API and shapes
# ----------------------------------------------------------------------------------------------


def test_reset_step_shapes_and_dtypes(env, step):
    params = env.default_params()
    obs, state = jax.jit(env.reset)(jax.random.PRNGKey(0), params)  # one compile, not one per op
    n = env.n_agents
    assert env.obs_dim == 2 + 2 * (n - 1) + 2 * env.size**2
    assert env.state_dim == 2 * n + 2 + 2 * env.size**2 + 1
    chex.assert_shape(obs, (n, env.obs_dim))
    chex.assert_type(obs, jnp.float32)
    chex.assert_shape(state.agents, (n, 2))
    chex.assert_shape(state.poacher, (2,))
    chex.assert_shape(state.t, ())
    chex.assert_type([state.agents, state.poacher, state.t], jnp.int32)
    gs = jax.jit(env.global_state)(state)
    chex.assert_shape(gs, (env.state_dim,))
    chex.assert_type(gs, jnp.float32)
    # reset places all agents and the poacher on distinct cells inside the grid
    cells = np.concatenate([np.asarray(state.agents), np.asarray(state.poacher)[None]])
    assert len({tuple(c) for c in cells.tolist()}) == n + 1
    assert cells.min() >= 0 and cells.max() < env.size
    assert int(state.t) == 0

    obs2, state2, reward, terminated, truncated, info = step(
        jax.random.PRNGKey(1), state, jnp.zeros((n,), jnp.int32), params
    )
    chex.assert_shape(obs2, (n, env.obs_dim))
    chex.assert_type(obs2, jnp.float32)
    chex.assert_shape(reward, (n,))
    chex.assert_type(reward, jnp.float32)
    chex.assert_shape([terminated, truncated, info["metrics"]["capture"]], ())
    assert terminated.dtype == jnp.bool_ and truncated.dtype == jnp.bool_
    assert int(state2.t) == 1
    chex.assert_trees_all_equal_shapes_and_dtypes(state, state2)
    np.testing.assert_array_equal(obs2, env.observe(state2))
    assert env.action_space.n == 5
    assert env.metric_names == ("capture",) and env.task_metric == "capture"


@pytest.mark.parametrize("num_cells,k", [(5, 2), (49, 4)])
def test_distinct_cells_is_a_uniform_sample_without_replacement(num_cells, k):
    """Reset's sampler has ``choice(replace=False)``'s law: picks distinct, every ordered tuple
    equally likely (chi-square over all 20 ordered pairs of 5 cells; over the 49 cells for each
    position of 4)."""
    from scipy import stats

    draws = np.asarray(
        jax.jit(jax.vmap(lambda key: distinct_cells(key, num_cells, k)))(
            jax.random.split(jax.random.PRNGKey(0), 40_000)
        )
    )
    assert draws.min() >= 0 and draws.max() < num_cells
    assert all(len(set(row)) == k for row in draws[:5000].tolist())
    if k == 2:
        counts = np.bincount(draws[:, 0] * num_cells + draws[:, 1], minlength=num_cells**2)
        counts = counts[
            [a * num_cells + b for a in range(num_cells) for b in range(num_cells) if a != b]
        ]
        assert counts.sum() == len(draws)
        assert stats.chisquare(counts).pvalue > 1e-3
    for j in range(k):
        assert stats.chisquare(np.bincount(draws[:, j], minlength=num_cells)).pvalue > 1e-3


def test_registry():
    assert "wildlife" in core.registered()
    env = core.make("wildlife", size=5, n_agents=2)
    assert isinstance(env, WildlifeMonitoring) and env.size == 5 and env.n_agents == 2
    with pytest.raises(ValueError, match=r"unknown env 'nope': registered envs are .*wildlife"):
        core.make("nope")
    with pytest.raises(ValueError, match=r"env 'wildlife'.*bogus"):
        core.make("wildlife", bogus=1)
    with pytest.raises(ValueError, match="registered twice"):
        core.register("wildlife", lambda: None)


def test_bad_inputs():
    with pytest.raises(ValueError, match=r"odd and >= 3.*got 8"):
        WildlifeMonitoring(size=8)
    with pytest.raises(ValueError, match=r"odd and >= 3"):
        core.make("wildlife", size=1)
    with pytest.raises(ValueError, match=r"noise level must be in \[0, 9\], got 10"):
        WildlifeMonitoring(noise=10)
    with pytest.raises(ValueError, match=r"noise level must be in \[0, 9\], got -1"):
        make_params(noise=-1)
    with pytest.raises(ValueError, match=r"poacher_move_prob must be in \[0, 1\]"):
        make_params(poacher_move_prob=1.5)
    with pytest.raises(ValueError, match=r"unknown slip mode 'wind': choose one of drift, uniform"):
        WildlifeMonitoring(slip="wind")
    with pytest.raises(ValueError, match=r"2 <= n_agents"):
        WildlifeMonitoring(n_agents=1)
    with pytest.raises(ValueError, match=r"max_steps must be >= 1"):
        WildlifeMonitoring(max_steps=0)
    with pytest.raises(ValueError, match=r"unknown group 'c3'"):
        WildlifeMonitoring(group_name="c3")
    with pytest.raises(ValueError, match=r"unknown group 'c3'"):
        core.make("wildlife", group="c3")
    # valid extremes are accepted
    assert float(WildlifeMonitoring(noise=9).default_params().noise) == 9.0
    assert float(make_params(noise=0).noise) == 0.0


# ----------------------------------------------------------------------------------------------
# Equivariance
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("group", ["c4", "d4"])
def test_step_equivariant_exactly_at_noise_zero(env, det_params, group):
    G = env.group(group)
    perm = G.action_perm

    def one(key, s, a, g):
        out = env.step(key, s, a, det_params)
        gs = env.transform_state(s, G, g)
        out_g = env.step(key, gs, perm[g][a], det_params)
        return out, out_g, env.transform_state(out[1], G, g)

    run = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None)))
    batch = 4096
    states, actions = random_batch(env, jax.random.PRNGKey(3), batch)
    keys = jax.random.split(jax.random.PRNGKey(4), batch)
    any_capture = False
    for g in range(G.size):
        (obs, s1, r, term, trunc, info), (obs_g, s1_g, r_g, term_g, trunc_g, info_g), s1_moved = (
            run(keys, states, actions, g)
        )
        np.testing.assert_array_equal(s1_g.agents, s1_moved.agents, err_msg=f"g={g}")
        np.testing.assert_array_equal(s1_g.poacher, s1_moved.poacher, err_msg=f"g={g}")
        np.testing.assert_array_equal(s1_g.t, s1.t)
        np.testing.assert_array_equal(r_g, r)
        np.testing.assert_array_equal(term_g, term)
        np.testing.assert_array_equal(trunc_g, trunc)
        np.testing.assert_array_equal(info_g["metrics"]["capture"], info["metrics"]["capture"])
        # the observations returned by the step transform with G.obs[g]
        np.testing.assert_allclose(obs_g, obs @ G.obs[g].T, atol=1e-6, err_msg=f"g={g}")
        any_capture |= bool(term.any())
    # the random batch exercises captures (and with them the capture rule's symmetry)
    assert any_capture


@pytest.mark.parametrize("group", ["c4", "d4"])
def test_observe_and_global_state_equivariant(env, group):
    G = env.group(group)
    states, _ = random_batch(env, jax.random.PRNGKey(5), 256)

    def one(s, g):
        gs = env.transform_state(s, G, g)
        return env.observe(s), env.observe(gs), env.global_state(s), env.global_state(gs)

    run = jax.jit(jax.vmap(one, in_axes=(0, None)))
    for g in range(G.size):
        obs, obs_g, st, st_g = run(states, g)
        chex.assert_shape(obs, (256, env.n_agents, env.obs_dim))
        np.testing.assert_allclose(obs_g, jnp.einsum("ij,bnj->bni", G.obs[g], obs), atol=1e-6)
        np.testing.assert_allclose(st_g, st @ G.state[g].T, atol=1e-6)
        if g > 0:  # the transform is not trivially the identity
            assert not np.allclose(st_g, st)


def test_transform_state_is_group_action(env):
    """transform_state(transform_state(s, h), g) == transform_state(s, g h); g^-1 undoes g."""
    G = env.group("d4")
    states, _ = random_batch(env, jax.random.PRNGKey(6), 256)

    @jax.jit
    def check(g, h):
        tf = lambda s, k: env.transform_state(s, G, k)  # noqa: E731
        twice = tf(tf(states, h), g)
        once = tf(states, G.table[g, h])
        back = tf(tf(states, g), G.inverse[g])
        return (
            jnp.all(twice.agents == once.agents) & jnp.all(twice.poacher == once.poacher),
            jnp.all(back.agents == states.agents) & jnp.all(back.poacher == states.poacher),
            jnp.all((once.agents >= 0) & (once.agents < env.size)),
        )

    gs, hs = np.meshgrid(np.arange(G.size), np.arange(G.size), indexing="ij")
    ok = jax.vmap(check)(jnp.asarray(gs.ravel()), jnp.asarray(hs.ravel()))
    for name, flags in zip(["composition", "inverse", "in grid"], ok):
        assert bool(flags.all()), name
    # hand case: quarter turn about the centre (3, 3) of a 7x7 grid: (x, y) -> (6 - y, x)
    s = make_state([[0, 0], [1, 5], [6, 2]], [4, 3])
    r = env.transform_state(s, G, 1)
    np.testing.assert_array_equal(r.agents, [[6, 0], [1, 1], [4, 6]])
    np.testing.assert_array_equal(r.poacher, [3, 4])
    # the d4 reflection "f" across the x axis through the centre: (x, y) -> (x, 6 - y)
    assert G.names[4] == "f"
    r = env.transform_state(s, G, 4)
    np.testing.assert_array_equal(r.agents, [[0, 6], [1, 1], [6, 4]])
    np.testing.assert_array_equal(r.poacher, [4, 3])


@functools.cache
def _poacher_fn(env):
    G = env.group("c4")

    def one(key, state, g, params):
        gs = env.transform_state(state, G, g)
        _, s1, *_ = env.step(key, gs, jnp.zeros((env.n_agents,), jnp.int32), params)
        back = env.transform_state(s1, G, G.inverse[g])
        return back.poacher[0] * env.size + back.poacher[1]

    return jax.jit(jax.vmap(one, in_axes=(0, None, None, None)))


def _next_poacher_counts(env, params, state, g, n_keys, seed):
    """Distribution of the poacher's next cell from ``g . state``, mapped back to
    the original frame."""
    keys = jax.random.split(jax.random.PRNGKey(seed), n_keys)
    cells = _poacher_fn(env)(keys, state, g, params)
    return np.bincount(np.asarray(cells), minlength=env.size**2) / n_keys


def test_poacher_move_equivariant_in_distribution(env):
    G = env.group("c4")
    params = env.default_params()  # poacher_move_prob 0.8
    assert float(params.poacher_move_prob) == pytest.approx(0.8)
    # agents far from the poacher: no capture, the poacher moves freely
    state = make_state([[0, 0], [0, 6], [6, 0]], [3, 3])
    n_keys = 4000
    p0 = _next_poacher_counts(env, params, state, 0, n_keys, seed=10)
    # stays w.p. 0.2 (no move), each of the 4 neighbours w.p. 0.8 / 4 = 0.2
    expected = np.zeros(env.size**2)
    for x, y in [(3, 3), (3, 4), (4, 3), (3, 2), (2, 3)]:
        expected[x * env.size + y] = 0.2
    assert np.abs(p0 - expected).sum() / 2 < 0.04
    for g in range(1, G.size):
        pg = _next_poacher_counts(env, params, state, g, n_keys, seed=10 + g)
        tv = np.abs(pg - p0).sum() / 2
        assert tv < 0.05, f"g={g}: total variation {tv}"


# ----------------------------------------------------------------------------------------------
# Slip noise
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module", params=["drift", "uniform"])
def slip_env(request):
    # two agents far apart on a 9x9 torus: a move covers at most 2 cells, so no collisions and no
    # capture can happen from FAR_STATE
    return WildlifeMonitoring(size=9, n_agents=2, slip=request.param)


FAR_STATE = make_state([[2, 2], [6, 6]], [2, 6])


@functools.cache
def _disp_fn(env):
    G = env.group("c4")
    perm = G.action_perm

    def one(key, g, acts, params):
        gs = env.transform_state(FAR_STATE, G, g)
        _, s1, *_ = env.step(key, gs, perm[g][acts], params)
        back = env.transform_state(s1, G, G.inverse[g])
        return (back.agents - FAR_STATE.agents + env.size // 2) % env.size - env.size // 2

    return jax.jit(jax.vmap(one, in_axes=(0, None, None, None)))


def _displacements(env, params, g, actions, n_keys, seed):
    """Displacement of every agent in the *original* frame after acting from ``g . FAR_STATE``."""
    keys = jax.random.split(jax.random.PRNGKey(seed), n_keys)
    return np.asarray(_disp_fn(env)(keys, g, jnp.asarray(actions, jnp.int32), params))


def _hist(disp):
    """Empirical distribution over displacement vectors (dict)."""
    keys, counts = np.unique(disp.reshape(-1, 2), axis=0, return_counts=True)
    return {tuple(k): c / counts.sum() for k, c in zip(keys.tolist(), counts)}


def _tv(p, q):
    return 0.5 * sum(abs(p.get(k, 0) - q.get(k, 0)) for k in set(p) | set(q))


def test_slip_symmetry(slip_env):
    env = slip_env
    params = make_params(noise=9, poacher_move_prob=0.0)
    n_keys = 3000
    d0 = _displacements(env, params, 0, [UP, RIGHT], n_keys, seed=20)
    p0 = _hist(d0[:, 0])
    if env.slip == "drift":
        # original: up (0,1) w.p. 0.1, up + east drift (1,1) w.p. 0.9
        assert p0.get((0, 1), 0) == pytest.approx(0.1, abs=0.03)
        assert p0.get((1, 1), 0) == pytest.approx(0.9, abs=0.03)
        # rotated by r90 the agent moves "left" and the east drift cancels it: mapped back the
        # agent mostly stays where it was -> not rotation-equivariant
        p1 = _hist(_displacements(env, params, 1, [UP, RIGHT], n_keys, seed=21)[:, 0])
        assert p1.get((0, 0), 0) == pytest.approx(0.9, abs=0.03)
        assert _tv(p0, p1) > 0.5
    else:
        # uniform push: (0,1) w.p. 0.1, then (0,2), (1,1), (0,0), (-1,1) w.p. 0.9 / 4 each
        assert p0.get((0, 1), 0) == pytest.approx(0.1, abs=0.03)
        for k in [(0, 2), (1, 1), (0, 0), (-1, 1)]:
            assert p0.get(k, 0) == pytest.approx(0.225, abs=0.04)
        for g in (1, 2, 3):
            dg = _displacements(env, params, g, [UP, RIGHT], n_keys, seed=21 + g)
            for agent in range(2):
                tv = _tv(_hist(d0[:, agent]), _hist(dg[:, agent]))
                assert tv < 0.06, f"g={g} agent={agent}: total variation {tv}"


@pytest.mark.parametrize("noise,expected", [(0, 0.0), (5, 0.5), (9, 0.9)])
def test_slip_probability(slip_env, noise, expected):
    env = slip_env
    params = make_params(noise=noise, poacher_move_prob=0.0)
    actions = [LEFT, STAY]  # with drift, left + east push = stay: still "not where intended"
    intended = np.array([[-1, 0], [0, 0]])
    d = _displacements(env, params, 0, actions, 4000, seed=30 + noise)
    slipped = np.any(d != intended[None], axis=-1)
    frac = slipped.mean()
    if noise == 0:
        assert frac == 0.0
    else:
        assert frac == pytest.approx(expected, abs=0.03)


# ----------------------------------------------------------------------------------------------
# Hand-built cases (7x7 grid, 3 agents)
# ----------------------------------------------------------------------------------------------


def _step(step, params, agents, poacher, actions, t=0, key=0):
    return step(
        jax.random.PRNGKey(key),
        make_state(agents, poacher, t),
        jnp.asarray(actions, jnp.int32),
        params,
    )


def test_collision_sends_both_back(step, det_params):
    # agents 0 (1,1) right and 1 (3,1) left both target (2,1); agent 2 moves up freely
    _, s, r, term, _, _ = _step(
        step, det_params, [[1, 1], [3, 1], [5, 5]], [6, 3], [RIGHT, LEFT, UP]
    )
    np.testing.assert_array_equal(s.agents, [[1, 1], [3, 1], [5, 6]])
    assert not bool(term)
    np.testing.assert_allclose(r, -0.05)


def test_collision_chain(step, det_params):
    # 0 and 1 clash at (2,1) and go back; agent 2 moved into 0's old cell (1,1) and must go back too
    _, s, *_ = _step(step, det_params, [[1, 1], [3, 1], [1, 0]], [6, 3], [RIGHT, LEFT, UP])
    np.testing.assert_array_equal(s.agents, [[1, 1], [3, 1], [1, 0]])
    # an agent moving onto a cell whose occupant stays is sent back; the stayer keeps its cell
    _, s, *_ = _step(step, det_params, [[1, 1], [2, 1], [5, 5]], [6, 3], [RIGHT, STAY, STAY])
    np.testing.assert_array_equal(s.agents, [[1, 1], [2, 1], [5, 5]])
    # swapping places is not a shared target cell: allowed
    _, s, *_ = _step(step, det_params, [[1, 1], [2, 1], [5, 5]], [6, 3], [RIGHT, LEFT, STAY])
    np.testing.assert_array_equal(s.agents, [[2, 1], [1, 1], [5, 5]])


def test_capture(step, env):
    params = env.default_params().replace(poacher_move_prob=jnp.float32(1.0))
    # agent 0 moves up onto the poacher (3,3); agent 1 at (4,3) is orthogonally
    # adjacent; agent 2 far
    _, s, r, term, trunc, info = _step(
        step, params, [[3, 2], [4, 3], [0, 0]], [3, 3], [UP, STAY, STAY]
    )
    assert bool(term) and not bool(trunc)
    chex.assert_shape(r, (3,))
    np.testing.assert_allclose(r, -0.05 + 2, rtol=1e-6)  # 2 capturing agents, every agent gets it
    assert float(info["metrics"]["capture"]) == 1.0
    np.testing.assert_array_equal(s.poacher, [3, 3])  # a caught poacher does not move
    # a third agent adjacent (3,4) takes part too: 3 capturing agents
    _, _, r, term, _, info = _step(step, params, [[3, 2], [4, 3], [3, 4]], [3, 3], [UP, STAY, STAY])
    assert bool(term)
    np.testing.assert_allclose(r, -0.05 + 3, rtol=1e-6)
    assert float(info["metrics"]["capture"]) == 1.0
    # capture at the last step is a termination, not a truncation
    _, _, r, term, trunc, _ = _step(
        step, params, [[3, 2], [4, 3], [0, 0]], [3, 3], [UP, STAY, STAY], t=99
    )
    assert bool(term) and not bool(trunc)
    # adjacency wraps around the torus: poacher (0,3), helper at (6,3)
    _, _, r, term, _, _ = _step(step, params, [[0, 2], [6, 3], [3, 0]], [0, 3], [UP, STAY, STAY])
    assert bool(term)
    np.testing.assert_allclose(r, 1.95, rtol=1e-6)


def test_no_capture_diagonal_or_alone(step, det_params):
    # second agent only diagonally adjacent (4,4) to the poacher (3,3)
    _, s, r, term, trunc, info = _step(
        step, det_params, [[3, 2], [4, 4], [0, 0]], [3, 3], [UP, STAY, STAY]
    )
    assert not bool(term) and not bool(trunc)
    np.testing.assert_allclose(r, -0.05)
    assert float(info["metrics"]["capture"]) == 0.0
    np.testing.assert_array_equal(s.agents[0], [3, 3])  # it is on the poacher, but alone
    # adjacent agents without one on the poacher do not capture
    _, _, r, term, _, _ = _step(
        step, det_params, [[3, 1], [4, 3], [2, 3]], [3, 3], [UP, STAY, STAY]
    )
    assert not bool(term)
    np.testing.assert_allclose(r, -0.05)


def test_truncation_at_max_steps(step, det_params, env):
    agents, poacher, acts = [[0, 0], [0, 6], [6, 0]], [3, 3], [STAY, STAY, STAY]
    _, s, _, term, trunc, _ = _step(step, det_params, agents, poacher, acts, t=env.max_steps - 2)
    assert not bool(trunc) and not bool(term) and int(s.t) == env.max_steps - 1
    _, s, _, term, trunc, _ = _step(step, det_params, agents, poacher, acts, t=env.max_steps - 1)
    assert bool(trunc) and not bool(term) and int(s.t) == env.max_steps


def test_truncation_short_episode():
    env = WildlifeMonitoring(max_steps=3)
    params = env.default_params().replace(poacher_move_prob=jnp.float32(0.0))
    s = make_state([[0, 0], [0, 6], [6, 0]], [3, 3])
    flags = []
    for t in range(3):
        _, s, _, term, trunc, _ = env.step(
            jax.random.PRNGKey(t), s, jnp.zeros(3, jnp.int32), params
        )
        flags.append((bool(term), bool(trunc)))
    assert flags == [(False, False), (False, False), (False, True)]


def test_torus_wrap_around(step, det_params, env):
    _, s, *_ = _step(step, det_params, [[0, 3], [6, 5], [2, 6]], [4, 0], [LEFT, RIGHT, UP])
    np.testing.assert_array_equal(s.agents, [[6, 3], [0, 5], [2, 0]])
    _, s, *_ = _step(step, det_params, [[3, 0], [1, 1], [5, 5]], [4, 2], [DOWN, STAY, STAY])
    np.testing.assert_array_equal(s.agents[0], [3, 6])


def test_observation_hand_case(env):
    n, c = env.size, env.size // 2
    # agent 0 at (0,0); poacher at (6,6) is offset (-1,-1) across the wrap; agent 1 at (3,0) is
    # offset (3,0); agent 2 at (0,4) is offset (0,-3) (4 wraps to -3 on a 7-torus)
    s = make_state([[0, 0], [3, 0], [0, 4]], [6, 6], t=25)
    o = np.asarray(env.observe(s))
    np.testing.assert_array_equal(o[0, :6], [-1, -1, 3, 0, 0, -3])
    grid = o[0, 6:].reshape(2, n, n)
    expected_poacher = np.zeros((n, n))
    expected_poacher[c - 1, c - 1] = 1
    expected_others = np.zeros((n, n))
    expected_others[c + 3, c] = 1
    expected_others[c, c - 3] = 1
    np.testing.assert_array_equal(grid[0], expected_poacher)
    np.testing.assert_array_equal(grid[1], expected_others)
    # agent 1 at (3,0): others are agent 0 (offset (-3,0)) then agent 2 (offset (-3, 4) -> (-3,-3))
    np.testing.assert_array_equal(o[1, 2:6], [-3, 0, -3, -3])
    # global state: centred positions, absolute images, time fraction
    gs = np.asarray(env.global_state(s))
    np.testing.assert_array_equal(gs[:8], np.array([0, 0, 3, 0, 0, 4, 6, 6]) - 3.0)
    img = gs[8:-1].reshape(2, n, n)
    assert img[0].sum() == 3 and img[0, 0, 0] == img[0, 3, 0] == img[0, 0, 4] == 1
    assert img[1].sum() == 1 and img[1, 6, 6] == 1
    assert gs[-1] == pytest.approx(0.25)


def test_egocentric_observation_holds_the_offsets_and_the_poacher_alone():
    """``obs=egocentric``: wrapped offsets to the other agents, then a one-channel image of the
    poacher centred on the agent (hand-computed for one state); no image of the other agents."""
    env = make_wildlife(obs="egocentric")
    n = env.size
    assert env.obs_dim == 2 * (env.n_agents - 1) + n * n
    state = WildlifeState(
        agents=jnp.array([[6, 1], [0, 0], [5, 6]], jnp.int32),
        poacher=jnp.array([4, 4], jnp.int32),
        t=jnp.zeros((), jnp.int32),
    )
    obs = np.asarray(env.observe(state))
    np.testing.assert_array_equal(
        obs[0, :4], [1, -1, -1, -2]
    )  # (0,0)-(6,1) and (5,6)-(6,1), wrapped
    image = np.zeros((n, n))
    image[3 - 2, 3 + 3] = 1.0  # the poacher at offset (-2, 3) from the centre cell (3, 3)
    np.testing.assert_array_equal(obs[0, 4:].reshape(n, n), image)
    assert obs[:, 4:].sum(axis=1).tolist() == [1.0, 1.0, 1.0]  # the poacher only, in every view
    with pytest.raises(ValueError, match="unknown wildlife observation"):
        make_wildlife(obs="pixels")
