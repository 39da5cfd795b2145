"""Measured symmetry breaking (``pse_jax.quantify``), the exact tabular check of Proposition 1
(``pse_jax.tabular``), the adaptive trust rule and adaptive MAPPO end to end.

Sizes are modest (48 triples x 24 next states per side, 100 permutations) and keys fixed; the
thresholds below were checked over several keys (numbers measured with other keys in comments).
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs import core, mpe, wildlife
from envs.core import stack_params
from envs.rollout import sample_states
from pse_jax import quantify, tabular
from pse_jax.breaking import median_bandwidth, mmd2_unbiased
from pse_jax.pse import PSEConfig, adaptive_trust

NUM_SAMPLES, SAMPLES, PERMS = 48, 24, 100
KEY = jax.random.PRNGKey(0)


@functools.cache
def measure_fn(env, num_permutations=PERMS):
    """``measure`` jitted once per env; params and key are arguments (noise levels
    share a compile)."""
    return jax.jit(
        lambda p, k: quantify.measure(
            env, p, k, num_samples=NUM_SAMPLES, samples=SAMPLES, num_permutations=num_permutations
        )
    )


def measured(env, params, key=KEY):
    """The pooled numbers (mean over non-identity elements) of ``measure``'s per-element result."""
    return jax.device_get(quantify.pooled(measure_fn(env)(params, key)))


def nav():
    return core.make("cooperative_navigation")


def wild(slip="drift"):
    return core.make("wildlife", slip=slip)


# ----------------------------------------------------------------------------------------------
# MMD pieces
# ----------------------------------------------------------------------------------------------


def _gaussian_mmd2(shift, n=40, d=2, repeats=200, bw=1.0, key=None):
    """``repeats`` unbiased MMD^2 of ``N(0, I)`` against ``N(shift * e_1, I)``,
    ``n`` points per side."""

    def one(k):
        kx, ky = jax.random.split(k)
        x = jax.random.normal(kx, (n, d))
        y = jax.random.normal(ky, (n, d)).at[:, 0].add(shift)
        return mmd2_unbiased(x, y, bw)

    key = jax.random.PRNGKey(7) if key is None else key
    return np.asarray(jax.jit(jax.vmap(one))(jax.random.split(key, repeats)))


def _gaussian_mmd2_exact(shift, d=2, bw=1.0):
    """Closed form for unit Gaussians and an RBF kernel of bandwidth ``bw``:
    ``E k(X, X') = c = (h^2 / (h^2 + 2))^(d/2)``, ``E k(X, Y) = c exp(-|mu|^2 / (2 (h^2 + 2)))``."""
    h2 = bw**2
    c = (h2 / (h2 + 2.0)) ** (d / 2)
    return 2.0 * c * (1.0 - math.exp(-(shift**2) / (2.0 * (h2 + 2.0))))


def test_mmd2_unbiased_same_distribution_is_centred_on_zero():
    vals = _gaussian_mmd2(0.0)
    se = vals.std() / np.sqrt(len(vals))
    # unbiased: the mean over repeats is within 3 s.e. of zero (a biased V-statistic, diagonal
    # included, would sit at about 2 (1 - 1/3) / 40 = 0.033, ~25 s.e. away)
    assert abs(vals.mean()) < 3 * se, (vals.mean(), se)
    assert (vals < 0).any()  # single estimates do go negative: no flooring inside the estimator


def test_mmd2_unbiased_shifted_distribution_matches_closed_form():
    vals = _gaussian_mmd2(2.0)  # shifted by 2 bandwidths
    se = vals.std() / np.sqrt(len(vals))
    exact = _gaussian_mmd2_exact(2.0)  # 0.3244
    assert vals.mean() > 0.25 and (vals > 0).all()
    assert abs(vals.mean() - exact) < 3 * se, (vals.mean(), exact, se)


def test_mmd2_unbiased_hand_case():
    # 1-D, two points against three (unequal sizes catch an m/n mix-up), bandwidth 1.5
    x = np.array([[0.0], [1.0]])
    y = np.array([[0.5], [2.0], [3.0]])
    bw = 1.5
    k = lambda a, b: np.exp(-((a - b) ** 2) / (2 * bw**2))  # noqa: E731
    sxx = 2 * k(0.0, 1.0) / (2 * 1)
    syy = 2 * (k(0.5, 2.0) + k(0.5, 3.0) + k(2.0, 3.0)) / (3 * 2)
    sxy = sum(k(a, b) for a in (0.0, 1.0) for b in (0.5, 2.0, 3.0)) / 6
    expected = sxx + syy - 2 * sxy
    got = float(mmd2_unbiased(jnp.asarray(x), jnp.asarray(y), bw))
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(
        float(mmd2_unbiased(jnp.asarray(y), jnp.asarray(x), bw)), expected, rtol=1e-5
    )
    # two points per side, 2-D, the same sample on both sides: 2 k12 - (2 + 2 k12) / 2 = k12 - 1
    z = jnp.asarray([[0.0, 0.0], [1.0, 1.0]])
    kz = math.exp(-2.0 / (2 * 1.0))
    np.testing.assert_allclose(
        float(mmd2_unbiased(z, z, 1.0)), kz + kz - 2 * (2 + 2 * kz) / 4, rtol=1e-5
    )


def test_median_bandwidth_hand_cases():
    bandwidth = jax.jit(median_bandwidth)  # one compile per shape, not one per operation
    # pairwise distances 3, 4, 5 -> median 4
    assert float(bandwidth(jnp.asarray([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]]))) == pytest.approx(4.0)
    # 1-D points 0, 1, 3, 7: distances 1, 3, 7, 2, 6, 4 -> median of six = (3 + 4) / 2
    assert float(bandwidth(jnp.asarray([[0.0], [1.0], [3.0], [7.0]]))) == pytest.approx(3.5)
    # identical points: floored at 1e-3
    assert float(bandwidth(jnp.zeros((5, 3)))) == pytest.approx(1e-3)


# ----------------------------------------------------------------------------------------------
# measure
# ----------------------------------------------------------------------------------------------


def assert_zero_eps(b):
    """An invariant deterministic reward: zero up to float32 rounding of the means of ``K`` equal
    rewards (measured: navigation eps_max 4.9e-7 with rewards ~ -5, wildlife 1.5e-9; not exactly
    0.0 as the module docstring says, because XLA rounds the per-row means differently)."""
    assert b.eps_mean < 1e-7 and b.eps_max < 2e-6 and b.eps_floor < 2e-6, (
        b.eps_mean,
        b.eps_max,
        b.eps_floor,
    )


def test_measure_exact_symmetry_deterministic_navigation():
    b = measured(nav(), mpe.make_params(0.0))
    assert_zero_eps(b)
    assert abs(b.mmd2) < 1e-6 and b.mmd2_se < 1e-6
    assert b.delta < 1e-3 and b.bound < 1e-1
    assert b.p_value > 0.5  # measured 1.0 (every permuted statistic ties with the observed one)
    assert b.bandwidth > 1.0 and b.reward_std > 0.0


@pytest.mark.parametrize(
    "make_env, params",
    [
        pytest.param(
            nav, mpe.make_params(0.0, 0.0, 2.0), id="navigation-isotropic"
        ),  # zero mean, variance 2: rough but flat ground
        # uniform slip (-m slow: test_proposition1_uniform_slip_is_symmetric_in_distribution checks
        # it exactly, also slow)
        pytest.param(
            functools.partial(wild, "uniform"),
            wildlife.make_params(6),
            id="wildlife-uniform-slip",
            marks=pytest.mark.slow,
        ),
    ],
)
def test_measure_zero_mean_noise_is_symmetric_in_distribution(make_env, params):
    b = measured(make_env(), params)
    # the noise is really on: next states vary (se > 0)
    assert b.mmd2_se > 0.0
    # mmd2 / se measured over keys 0, 1, 2: navigation -0.05, -0.5, -1.2; wildlife -0.2, -0.4, -1.5
    assert abs(b.mmd2) < 3 * b.mmd2_se, (b.mmd2, b.mmd2_se)
    assert b.p_value > 0.01  # measured 0.42-0.76 (navigation), 0.55-0.86 (wildlife)


# wildlife's drift: -m slow (the default suite measures it per element in
# test_egocentric_trust_does_not_leak_to_elements_that_reverse_the_drift, and the permutation
# test on navigation's slope here)
@pytest.mark.parametrize(
    "make_env, params",
    [
        pytest.param(wild, wildlife.make_params(6), marks=pytest.mark.slow),  # drift slip east
        (nav, mpe.make_params(2.0)),  # mean = variance = 2: a slope
    ],
    ids=["wildlife-drift", "navigation-slope"],
)
def test_measure_drift_breaks_the_symmetry(make_env, params):
    b = measured(make_env(), params)
    # mmd2 / se measured over keys 0, 1, 2: wildlife 10.8, 9.7, 12.0; navigation 13.4, 9.3, 9.9
    assert b.mmd2 > 5 * b.mmd2_se, (b.mmd2, b.mmd2_se)
    assert b.delta > 0.05 and b.delta == pytest.approx(math.sqrt(b.mmd2), rel=1e-4)
    assert b.p_value <= 0.05  # measured 1/101 each: no permuted statistic reaches the observed one
    assert b.bound >= 0.99 * b.delta / 0.01 * 0.999


@pytest.mark.parametrize(
    "make_env, params",
    [(wild, wildlife.make_params(0)), (nav, mpe.make_params(0.0))],
    ids=["wildlife", "navigation"],
)
def test_measure_invariant_reward_gives_zero_eps(make_env, params):
    b = measured(make_env(), params)
    assert_zero_eps(b)
    assert b.p_value > 0.05  # wildlife at noise 0 is symmetric (the poacher's move is uniform)


def test_sample_states_come_from_rollouts():
    env = wild()
    states = jax.device_get(jax.jit(lambda k: sample_states(env, env.default_params(), k, 32))(KEY))
    assert states.agents.shape == (32, env.n_agents, 2) and states.t.shape == (32,)
    assert (states.t > 0).any() and (states.t <= env.max_steps).all()
    assert (states.agents >= 0).all() and (states.agents < env.size).all()


def test_measure_with_given_states_and_no_permutations():
    """States passed in are the ones measured, and ``num_permutations=0`` only drops the p-value."""
    env, params = nav(), mpe.make_params(2.0)
    n = NUM_SAMPLES
    # measure samples its states with the first of five subkeys: pass those very states in
    k_s, k_a = jax.random.split(KEY, 5)[:2]
    states = jax.jit(lambda p, k: sample_states(env, p, k, n))(params, k_s)
    actions = jax.random.randint(k_a, (n, env.n_agents), 0, env.action_space.n)
    fn = jax.jit(
        lambda p, k, s, a: quantify.measure(
            env, p, k, states=s, actions=a, samples=SAMPLES, num_permutations=0
        )
    )
    given_ = jax.device_get(quantify.pooled(fn(params, KEY, states, actions)))
    internal = measured(env, params)
    assert np.isnan(given_.p_value) and not np.isnan(internal.p_value)
    for f in (
        "eps_mean",
        "eps_max",
        "eps_floor",
        "delta",
        "mmd2",
        "mmd2_se",
        "bound",
        "bandwidth",
        "reward_std",
    ):
        np.testing.assert_allclose(
            getattr(given_, f), getattr(internal, f), rtol=1e-4, atol=1e-7, err_msg=f
        )
    # other states (here: all the same reset state) give other numbers
    _, s0 = env.reset(jax.random.PRNGKey(3), params)
    same = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), s0)
    other = jax.device_get(quantify.pooled(fn(params, KEY, same, actions)))
    assert other.bandwidth == pytest.approx(1e-3)  # every global state identical: the floor
    assert other.mmd2 != pytest.approx(internal.mmd2, rel=1e-3)


# ----------------------------------------------------------------------------------------------
# sweep
# ----------------------------------------------------------------------------------------------


# quantify.sweep's per-element levels stay in the default suite (wildlife_d4_drift, the CLI test)
@pytest.mark.slow
def test_sweep_wildlife_drift_levels_in_one_call():
    levels = [0, 3, 6, 9]
    label, env, stacked = wild().noise_sweeps(levels)[0]
    assert env.slip == "drift"
    fn = jax.jit(
        lambda p, k: quantify.sweep(
            env, p, k, num_samples=NUM_SAMPLES, samples=SAMPLES, num_permutations=50
        )
    )
    per_element = jax.device_get(fn(stacked, KEY))
    for f in per_element._fields:
        assert np.shape(getattr(per_element, f)) == (4, env.group().size), f
    b = jax.device_get(quantify.pooled(per_element))
    for f in b._fields:
        assert np.shape(getattr(b, f)) == (4,), f
    assert np.all(b.bandwidth == b.bandwidth[0])  # one scale for every level
    # delta measured over keys 0, 1, 2: [0.024, 0.20, 0.41, 0.61], [0, 0.21, 0.41, 0.55],
    # [0, 0.19, 0.39, 0.54]
    assert b.delta[0] < 0.1
    assert np.all(np.diff(b.delta) > 0.05), b.delta
    assert np.all(np.diff(b.bound) > 0), b.bound  # e.g. [2.4, 19.3, 41.8, 64.0]
    assert np.all(b.p_value[1:] <= 0.05) and b.p_value[0] > 0.05


# ----------------------------------------------------------------------------------------------
# Per group element
# ----------------------------------------------------------------------------------------------


@functools.cache
def wildlife_d4_drift():
    """Per-element breaking of wildlife with east drift at levels 0, 3, 9 under D4 (one call)."""
    levels = [0, 3, 9]
    _, env, stacked = core.make("wildlife", group="d4").noise_sweeps(levels)[0]
    fn = jax.jit(
        lambda p, k: quantify.sweep(
            env, p, k, num_samples=NUM_SAMPLES, samples=SAMPLES, num_permutations=PERMS
        )
    )
    b = fn(stacked, KEY)
    return env.group().names, jax.device_get(b), jax.device_get(quantify.exact_elements(b))


# ~32 s; per-element trust under drift is in the default run's adaptive MAPPO test
@pytest.mark.slow
def test_per_element_drift_keeps_the_reflection_that_fixes_its_axis():
    """East drift commutes with ``y -> -y`` (element ``f``): that element stays exact at every
    level, while every quarter turn (and every other reflection) breaks."""
    names, b, exact = wildlife_d4_drift()
    assert names[4] == "f"
    f = names.index("f")
    for i in range(3):
        # delta within noise of 0 (MMD² within 3 s.e.), p not small. f measured over keys 0, 1, 2:
        # MMD²/s.e. at most 1.6, p >= 0.04 (the elements share their (s, a) samples, so an unlucky
        # draw lowers the identity's p-value with f's: key 1, level 3, identity 0.01, f 0.04)
        assert b.mmd2[i, f] < 3 * b.mmd2_se[i, f], (i, b.mmd2[i, f], b.mmd2_se[i, f])
        assert b.p_value[i, f] > 0.01, (i, b.p_value[i, f])
        assert exact[i, f]
    for i in (1, 2):  # drift 3 and 9: measured MMD²/s.e. >= 7 for every broken element
        for g in ("r90", "r180", "r270", "r90f", "r180f", "r270f"):
            j = names.index(g)
            assert b.p_value[i, j] <= 0.02 and b.mmd2[i, j] > 5 * b.mmd2_se[i, j], (
                i,
                g,
                b.mmd2[i, j],
            )
            assert not exact[i, j]
        # the broken elements' delta dwarfs the exact one's
        assert (
            b.delta[i, f] < 0.4 * b.delta[i, names.index("r90")]
        )  # measured <= 0.31 (key 1, level 3)
    # the identity is a null control: never significantly above zero
    assert np.all(b.mmd2[:, 0] < 3 * b.mmd2_se[:, 0]) and np.all(exact[:, 0])


def test_per_element_slope_keeps_the_diagonal_reflection():
    """A slope of mean (m, m) on both coordinates commutes with the swap ``(x, y) -> (y, x)``
    (element ``r90f``), and with nothing else of D4."""
    env = nav()
    names = env.group().names
    b = jax.device_get(measure_fn(env)(mpe.make_params(2.0), KEY))
    j = names.index("r90f")
    # measured over keys 0, 1, 2: MMD²/s.e. -2.1, -0.4, 1.6 (the others 17-28); p 0.94, 0.57, 0.04
    assert b.mmd2[j] < 3 * b.mmd2_se[j] and b.p_value[j] > 0.01, (b.mmd2[j], b.p_value[j])
    for g in ("r90", "r180", "r270", "f", "r180f", "r270f"):
        k = names.index(g)
        assert b.mmd2[k] > 5 * b.mmd2_se[k], (g, b.mmd2[k], b.mmd2_se[k])


def test_pooled_hand_case():
    G = 3
    z = lambda *v: jnp.asarray(v, jnp.float32)  # noqa: E731
    b = quantify.Breaking(
        eps_mean=z(0.0, 0.0, 0.4),
        eps_max=z(0.0, 1.0, 3.0),
        eps_floor=z(0.1, 0.1, 0.3),
        eps_se=z(0.01, 0.02, 0.04),
        delta=z(0.0, 0.5, 0.1),
        delta_se=z(0.1, 0.1, 0.1),
        mmd2=z(0.0, 0.25, 0.01),
        mmd2_se=z(0.01, 0.03, 0.04),
        p_value=z(0.8, 0.01, 0.3),
        bound=z(0.0, 10.0, 5.0),
        bandwidth=z(2.0, 2.0, 2.0),
        reward_std=z(1.0, 1.0, 1.0),
    )
    p = jax.device_get(quantify.pooled(b))
    assert p.eps_mean == pytest.approx(0.2) and p.eps_max == pytest.approx(3.0)  # identity left out
    assert p.mmd2 == pytest.approx(0.13) and p.delta == pytest.approx(math.sqrt(0.13))
    assert p.mmd2_se == pytest.approx(0.035)  # correlated elements: the mean s.e. (an upper bound)
    assert p.eps_se == pytest.approx(0.03)
    assert p.p_value == pytest.approx(0.01) and p.bound == pytest.approx(7.5)
    exact = np.asarray(quantify.exact_elements(b))
    # element 1: MMD² 0.25 > 3 x 0.03; element 2: MMD² within 3 s.e. but
    # eps 0.4 > 0.1 x reward spread
    np.testing.assert_array_equal(exact, [True, False, False])
    b2 = b._replace(eps_mean=z(0.0, 0.0, 0.05))
    np.testing.assert_array_equal(np.asarray(quantify.exact_elements(b2)), [True, False, True])
    assert G == exact.shape[0]


# ~30 s: two D4 sweeps compiled; measure and sweep are checked in-process by default
@pytest.mark.slow
def test_quantify_cli_prints_elements_and_writes_them(tmp_path, capsys):
    rc = quantify.main(
        [
            "env=wildlife",
            "env.group=d4",
            "levels=[0,6]",
            "num_samples=16",
            "samples=8",
            "permutations=20",
            f"out={tmp_path}",
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "per element" in out and "exact at every level" in out and "r270f" in out
    import json

    table = json.loads((tmp_path / "table.json").read_text())
    assert table["elements"] == ["e", "r90", "r180", "r270", "f", "r90f", "r180f", "r270f"]
    sweep = table["sweeps"]["drift slip (breaks C4)"]
    assert np.shape(sweep["elements"]["delta"]) == (2, 8) and len(sweep["pooled"]["delta"]) == 2
    assert (tmp_path / "breaking.png").exists()


# ----------------------------------------------------------------------------------------------
# Tabular Proposition 1
# ----------------------------------------------------------------------------------------------


@functools.cache
def prop1(noise, slip="drift"):
    return tabular.check_proposition1(size=5, n_agents=2, noise=noise, slip=slip, gamma=0.9)


def test_proposition1_exact_symmetry_at_noise_0():
    c = prop1(0)
    assert c.gap < 1e-5 and c.eps < 1e-5 and c.delta < 1e-5
    assert c.gap <= c.bound + 1e-5
    assert c.iterations < 2000  # value iteration converged


@pytest.mark.parametrize("noise", [3, 9])
def test_proposition1_bound_holds_under_drift(noise):
    c = prop1(noise)
    # measured: level 3 gap 0.344, bound 14.7; level 9 gap 0.664, bound 32.1
    assert c.gap <= c.bound + 1e-5
    assert c.gap > 0.01 and c.eps > 0 and c.delta > 0  # the symmetry is really broken
    assert c.tightness == pytest.approx(c.gap / c.bound)
    assert c.iterations < 2000


def test_proposition1_breaking_grows_with_drift():
    lo, hi = prop1(3), prop1(9)
    assert hi.gap > lo.gap and hi.bound > lo.bound


@pytest.mark.slow
def test_proposition1_uniform_slip_is_symmetric_in_distribution():
    c = prop1(5, "uniform")
    assert c.gap < 1e-4 and c.eps < 1e-4 and c.delta < 1e-4
    assert c.gap <= c.bound + 1e-5


def test_enumerate_states_and_state_index_round_trip():
    env = wildlife.WildlifeMonitoring(size=3, n_agents=2)
    states = tabular.enumerate_states(env)
    S = 9**3
    assert states.agents.shape == (S, 2, 2) and states.poacher.shape == (S, 2)
    np.testing.assert_array_equal(np.asarray(tabular.state_index(env, states)), np.arange(S))
    rows = np.concatenate(
        [np.asarray(states.agents).reshape(S, -1), np.asarray(states.poacher)], axis=1
    )
    assert len({tuple(r) for r in rows.tolist()}) == S  # every placement exactly once
    # hand case: agents at cells 1 = (0, 1) and 6 = (2, 0), poacher at 4 = (1, 1): 1*81 + 6*9 + 4
    s = wildlife.WildlifeState(
        agents=jnp.asarray([[0, 1], [2, 0]]), poacher=jnp.asarray([1, 1]), t=jnp.int32(0)
    )
    assert int(tabular.state_index(env, s)) == 139
    np.testing.assert_array_equal(np.asarray(states.agents[139]), [[0, 1], [2, 0]])
    np.testing.assert_array_equal(np.asarray(states.poacher[139]), [1, 1])
    acts = tabular.joint_actions(env)
    np.testing.assert_array_equal(np.asarray(tabular.state_index_actions(acts, 5)), np.arange(25))


@pytest.mark.parametrize("slip", ["drift", "uniform"])
@pytest.mark.parametrize("noise, move_prob", [(0, 0.8), (3, 0.8), (9, 0.3)])
def test_noise_outcomes_probabilities_sum_to_one(slip, noise, move_prob):
    env = wildlife.WildlifeMonitoring(size=5, n_agents=2, slip=slip)
    params = wildlife.make_params(noise, poacher_move_prob=move_prob)
    outcomes, probs = env.noise_outcomes(params)
    per_agent = 2 if slip == "drift" else 5
    assert probs.shape == (per_agent**2 * 5,) and outcomes.slips.shape == (per_agent**2 * 5, 2)
    assert float(probs.sum()) == pytest.approx(1.0, abs=1e-6) and (np.asarray(probs) >= 0).all()
    slips = np.asarray(outcomes.slips)
    for i in range(2):  # each agent's slip probability is noise / 10
        assert float(np.asarray(probs)[slips[:, i]].sum()) == pytest.approx(noise / 10, abs=1e-6)
    assert float(np.asarray(probs)[np.asarray(outcomes.poacher_moves)].sum()) == pytest.approx(
        move_prob, abs=1e-6
    )


@pytest.mark.parametrize("slip", ["drift", "uniform"])
def test_noise_outcomes_match_sampled_next_states(slip):
    """The exact next-state distribution from ``noise_outcomes`` matches
    ``sample_noise`` frequencies."""
    env = wildlife.WildlifeMonitoring(size=5, n_agents=2, slip=slip)
    params = wildlife.make_params(5)
    state = wildlife.WildlifeState(
        agents=jnp.asarray([[0, 0], [2, 3]]), poacher=jnp.asarray([4, 1]), t=jnp.int32(0)
    )
    actions = jnp.asarray([1, 4])  # up, left
    outcomes, probs = env.noise_outcomes(params)
    nxt = lambda o: tabular.state_index(env, env.transition(state, actions, o, params)[0])  # noqa: E731
    exact_idx = np.asarray(jax.vmap(nxt)(outcomes))
    exact = {}
    for i, p in zip(exact_idx.tolist(), np.asarray(probs).tolist()):
        exact[i] = exact.get(i, 0.0) + p
    N = 20_000

    @jax.jit
    def sample(keys):
        noise = jax.vmap(env.sample_noise, in_axes=(0, None))(keys, params)
        return jax.vmap(nxt)(noise), noise.slips

    sampled, slips = jax.device_get(sample(jax.random.split(jax.random.PRNGKey(1), N)))
    idx, counts = np.unique(sampled, return_counts=True)
    assert set(idx.tolist()) <= set(exact)  # nothing reachable that the outcomes miss
    freq = dict(zip(idx.tolist(), (counts / N).tolist()))
    for i, p in exact.items():
        assert abs(freq.get(i, 0.0) - p) < 5 * math.sqrt(p * (1 - p) / N) + 1e-3, (
            i,
            p,
            freq.get(i),
        )
    # and the raw slip frequency of sample_noise is the slip probability
    assert float(slips.mean()) == pytest.approx(0.5, abs=0.01)


# ----------------------------------------------------------------------------------------------
# Adaptive rule
# ----------------------------------------------------------------------------------------------


def trust(eps=0.0, mmd2=0.0, se=1e-6, reward=1.0, gamma=0.9, scale=1.0, eps_se=0.0):
    f = jnp.float32
    return float(adaptive_trust(f(eps), f(eps_se), f(mmd2), f(se), f(reward), gamma, scale))


def test_adaptive_trust_hand_cases():
    assert trust() == 1.0
    assert trust(eps=0.0, mmd2=-0.01, se=0.0) == 1.0  # a negative MMD^2 estimate counts as none
    # rho = eps / R = 0.3 / 1 equals scale -> 1/2; three times the scale -> 1/4
    assert trust(eps=0.3, scale=0.3) == pytest.approx(0.5, rel=1e-5)
    assert trust(eps=0.9, scale=0.3) == pytest.approx(0.25, rel=1e-5)
    # rho = gamma * sqrt(mmd2 - 3 se) / (1 - gamma) = 0.9 * 0.2 / 0.1 = 1.8
    assert trust(mmd2=0.04 + 3e-3, se=1e-3, scale=1.8) == pytest.approx(0.5, rel=1e-4)
    # both terms: 0.5 / 2 + 1.8 = 2.05
    assert trust(eps=0.5, reward=2.0, mmd2=0.043, se=1e-3, scale=2.05) == pytest.approx(
        0.5, rel=1e-4
    )


def test_adaptive_trust_ignores_eps_within_three_standard_errors():
    assert trust(eps=0.29, eps_se=0.1) == 1.0
    # eps 0.6 less 3 x 0.1 leaves 0.3 = scale -> 1/2
    assert trust(eps=0.6, eps_se=0.1, scale=0.3) == pytest.approx(0.5, rel=1e-5)
    assert trust(eps=0.6, eps_se=0.0) < trust(eps=0.6, eps_se=0.1) < 1.0


def test_adaptive_trust_ignores_mmd2_within_three_standard_errors():
    assert trust(mmd2=0.029, se=0.01) == 1.0
    assert trust(mmd2=0.0299, se=0.01, gamma=0.99) == 1.0
    assert trust(mmd2=0.031, se=0.01) < 1.0
    assert trust(mmd2=0.05, se=0.0) < trust(mmd2=0.05, se=0.01) < 1.0


HYP = settings(max_examples=30, deadline=None)


@HYP
@given(
    a=st.floats(0.0, 1.0),
    b=st.floats(0.0, 1.0),
    gamma=st.floats(0.5, 0.99),
    scale=st.floats(0.1, 10.0),
)
def test_adaptive_trust_decreases_with_delta(a, b, gamma, scale):
    lo, hi = min(a, b), max(a, b)
    t_lo, t_hi = (
        trust(mmd2=lo, se=1e-6, gamma=gamma, scale=scale),
        trust(mmd2=hi, se=1e-6, gamma=gamma, scale=scale),
    )
    assert 0.0 < t_hi <= t_lo <= 1.0
    if hi - lo > 1e-3:
        assert t_hi < t_lo


@HYP
@given(
    a=st.floats(0.0, 5.0),
    b=st.floats(0.0, 5.0),
    reward=st.floats(0.01, 10.0),
    scale=st.floats(0.1, 10.0),
    mmd2=st.floats(0.0, 0.5),
)
def test_adaptive_trust_decreases_with_eps(a, b, reward, scale, mmd2):
    lo, hi = min(a, b), max(a, b)
    kw = dict(mmd2=mmd2, se=1e-6, reward=reward, gamma=0.9, scale=scale)
    t_lo, t_hi = trust(eps=lo, **kw), trust(eps=hi, **kw)
    assert 0.0 < t_hi <= t_lo <= 1.0
    if (hi - lo) / reward > 1e-3:
        assert t_hi < t_lo


def test_pse_config_adaptive_validation():
    cfg = PSEConfig(mode="pse", weight="adaptive")
    assert cfg.adaptive and cfg.augments
    for mode in (
        "da",
        "none",
    ):  # no consistency term: its weight defaults to 0, adaptive is refused
        assert PSEConfig(mode=mode).weight == 0.0 and not PSEConfig(mode=mode).adaptive
        with pytest.raises(ValueError, match="pse.weight=adaptive needs pse=pse"):
            PSEConfig(mode=mode, weight="adaptive")
    assert PSEConfig().weight == "adaptive"
    with pytest.raises(ValueError, match="bogus"):
        PSEConfig(weight="bogus")
    with pytest.raises(ValueError):
        PSEConfig(weight="adaptive", adaptive_scale=0.0)
    assert not PSEConfig(weight=0.3).adaptive


def test_element_weights_adaptive_and_fixed():
    cfg = PSEConfig(mode="pse", weight="adaptive", adaptive_max=0.2, fade=0.5)
    trust = jnp.asarray([1.0, 1.0, 0.2, 0.0])
    for progress, early in ((0.0, 1.0), (0.25, 0.5), (0.5, 0.0), (1.0, 0.0)):
        w, share = jax.device_get(cfg.element_weights(progress, trust))
        expected = (
            np.asarray(trust) + (1 - np.asarray(trust)) * early
        )  # full early, the measured trust after `fade`
        np.testing.assert_allclose(share, expected, rtol=1e-6)
        np.testing.assert_allclose(w, 0.2 * expected, rtol=1e-6)
        assert share[0] == share[1] == 1.0  # exact elements keep full weight the whole run
    # fade = 0: the measured trust from the start
    now = PSEConfig(mode="pse", weight="adaptive", fade=0.0)
    np.testing.assert_allclose(jax.device_get(now.element_weights(0.0, trust))[1], trust)
    # fixed weights follow their schedule whatever the trust, and every image counts fully
    fixed = PSEConfig(weight=0.3)
    lin_fixed = PSEConfig(weight=0.3, weight_end=0.1, schedule="linear")
    for p in (0.0, 0.5, 1.0):
        w, share = jax.device_get(fixed.element_weights(p, trust))
        np.testing.assert_allclose(w, 0.3, rtol=1e-6)
        np.testing.assert_array_equal(share, 1.0)
    np.testing.assert_allclose(
        jax.device_get(lin_fixed.element_weights(0.5, trust))[0], 0.2, rtol=1e-6
    )
    with pytest.raises(ValueError, match="fade"):
        PSEConfig(weight="adaptive", fade=1.5)


# ----------------------------------------------------------------------------------------------
# Adaptive MAPPO end to end
# ----------------------------------------------------------------------------------------------


def test_adaptive_mappo_trust_follows_measured_breaking_per_element():
    from train import make_train
    from train.mappo import MAPPOConfig

    env = core.make("wildlife", group="d4")
    names = env.group().names
    cfg = MAPPOConfig(
        total_steps=400,
        num_envs=4,
        rollout_len=50,
        update_epochs=1,
        num_minibatches=1,
        hidden=(32, 32),
        pse=PSEConfig(
            mode="pse", weight="adaptive", remeasure_every=1, measure_samples=16, fade=0.5
        ),
    )
    assert cfg.num_updates == 2
    # noise 0 and noise 8 (drift) as one vmap over env params: one compile
    stacked = stack_params([wildlife.make_params(0), wildlife.make_params(8)])
    fn = jax.jit(jax.vmap(lambda p, k: make_train(cfg, env, p)(k), in_axes=(0, None)))
    ls, m = jax.device_get(fn(stacked, jax.random.PRNGKey(0)))
    assert ls.trust.shape == (2, 8) and ls.breaking.shape == (2, 8, 4)
    assert np.all(ls.trust[:, 0] == 1.0)  # the identity
    # noise 0: every element trusted; drift 8: the quarter turns distrusted, the reflection f kept
    assert np.all(ls.trust[0] > 0.8), ls.trust[0]
    for g in ("r90", "r180", "r270", "r90f", "r180f", "r270f"):
        assert m[f"trust_{g}"][1, 0] < 0.3, (g, m[f"trust_{g}"][1])  # measured in the first update
        assert m[f"trust_{g}"][1, -1] < 0.3, (g, m[f"trust_{g}"][1])
        assert m[f"delta_{g}"][1, -1] > m[f"delta_{g}"][0, -1] + 0.2
    assert m["trust_f"][1, -1] > 0.8, m["trust_f"][1]
    # weights: adaptive_max x (trust + (1 - trust) x (1 - progress / fade)); progress 0 then 1/2,
    # and 0 for an element below the floor (pse.floor)
    for g in names[1:]:
        np.testing.assert_allclose(
            m[f"weight_{g}"][:, 0], 0.1, rtol=1e-5
        )  # full trust at the start
        t = m[f"trust_{g}"][:, 1]
        expected = np.where(t >= cfg.pse.floor, 0.1 * t, 0.0)
        np.testing.assert_allclose(m[f"weight_{g}"][:, 1], expected, rtol=1e-4, atol=1e-8)
    assert any(
        m[f"weight_{g}"][1, 1] == 0.0 for g in names[1:]
    )  # drift 8 breaks some element below the floor
    np.testing.assert_allclose(
        ls.breaking[:, 1:, 1], np.stack([m[f"delta_{g}"][:, -1] for g in names[1:]], 1)
    )
    for k in ("pg_loss", "value_loss", "consistency", "symmetry_trust"):
        assert np.all(np.isfinite(m[k])), k


@pytest.mark.slow
def test_egocentric_trust_does_not_leak_to_elements_that_reverse_the_drift():
    """Under east drift (levels 6 and 8, D4, the default measurement size) every element that maps
    east to west (r180, and the reflection across the vertical axis) is distrusted (< 0.05) on
    the egocentric observation, while the reflection across the drift axis keeps its trust. The
    measurement compares absolute next states (``breaking_state``, the full observation mode's
    global state): the egocentric global state's relative offsets hide the drift's direction."""
    from train import adaptive

    pcfg = PSEConfig(mode="pse")
    env, full = (core.make("wildlife", group="d4", obs=obs) for obs in ("egocentric", "full"))
    group = env.group()
    params = stack_params([wildlife.make_params(6), wildlife.make_params(8)])

    def one(p):
        states = sample_states(env, p, jax.random.PRNGKey(1), pcfg.measure_samples)
        actions = env.action_space.sample(
            jax.random.PRNGKey(2), (pcfg.measure_samples, env.n_agents)
        )
        trust = adaptive.measure(env, group, pcfg, 0.99, jax.random.PRNGKey(3), p, states, actions)
        seen = jax.vmap(env.breaking_state)(states), jax.vmap(full.global_state)(states)
        return trust[0], seen

    trust, (ego, absolute) = jax.device_get(jax.jit(jax.vmap(one))(params))  # trust [levels, G]
    np.testing.assert_array_equal(ego, absolute)
    east = np.array([1, 0])
    images = np.asarray(group.vec) @ east  # [G, 2]: where each element sends east
    reverses = [g for g in range(group.size) if np.array_equal(images[g], -east)]
    keeps = [g for g in range(group.size) if np.array_equal(images[g], east)]
    assert {group.names[g] for g in reverses} == {"r180", "r180f"}
    assert {group.names[g] for g in keeps} == {"e", "f"}  # f: the reflection across the drift axis
    assert np.all(trust[:, reverses] < 0.05), trust
    assert np.all(trust[:, keeps] > 0.5), trust
