"""The formation-change env (envs/formation/, MuJoCo MJX): model, wheel kinematics, resting on
terrain, per-env batched terrain, D4 equivariance on flat ground, terrain scaling, rewards and
metrics on hand-built cases, group action on wheel speeds, bad input, the registry without
mujoco, the GIF renderer, long random rollouts without NaN and the batched-Cholesky hang.

MJX compiles slowly on this CPU: every fast test reuses the module's jitted ``reset``/``step``
(one compiled shape); only the slow tests compile more.
"""

import importlib.util
import math
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("mujoco.mjx")

from envs import core  # noqa: E402
from envs.formation import (  # noqa: E402
    BODY_RADIUS,
    MAX_WHEEL_SPEED,
    MJX_EXTRA_HINT,
    TIPPED_UP_Z,
    WHEEL_RADIUS,
    FormationChange,
    FormationState,
    make_params,
    terrain_heights,
)
from pse_jax.symmetry import GroupError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FAR_OBSTACLES = [[-0.6, 0.6], [0.6, -0.6]]  # out of the way of hand cases near the centre
V_MAX = MAX_WHEEL_SPEED * WHEEL_RADIUS  # 0.129 m/s
DT = 0.05  # one control step (5 x 0.01 s)


@pytest.fixture(scope="module")
def env():
    return core.make("formation")


@pytest.fixture(scope="module")
def jstep(env):
    return jax.jit(env.step)


@pytest.fixture(scope="module")
def jreset(env):
    return jax.jit(env.reset)


P_FLAT = make_params(0.0)
P_ROUGH = make_params(4.0)


def hand_state(env, xy, heading, goals, obstacles=FAR_OBSTACLES, terrain=None, t=0):
    xy = jnp.asarray(xy, jnp.float32)
    terrain = jnp.zeros((env.grid, env.grid)) if terrain is None else terrain
    nv = env.mj_model.nv
    return FormationState(
        qpos=env.initial_qpos(xy, jnp.asarray(heading, jnp.float32), terrain),
        qvel=jnp.zeros(nv),
        qacc_warmstart=jnp.zeros(nv),
        terrain=terrain,
        goals=jnp.asarray(goals, jnp.float32),
        obstacles=jnp.asarray(obstacles, jnp.float32),
        t=jnp.asarray(t, jnp.int32),
    )


SPREAD = [[-0.3, -0.3], [0.3, -0.3], [0.3, 0.3], [-0.3, 0.3]]


def run(jstep, state, actions, params, steps):
    rewards, obs, info = [], None, None
    for k in range(steps):
        obs, state, reward, term, trunc, info = jstep(
            jax.random.PRNGKey(k), state, jnp.asarray(actions, jnp.float32), params
        )
        rewards.append(reward)
    return obs, state, jnp.stack(rewards), info


def yaw(env, state):
    h = np.asarray(env.headings(state))
    return np.arctan2(h[:, 1], h[:, 0])


# ----------------------------------------------------------------------------------------------
# Model, shapes, observations
# ----------------------------------------------------------------------------------------------


def test_model_shapes_and_observation_definition(env, jreset):
    assert (env.n_agents, env.obs_dim, env.state_dim) == (4, 8, 2 * (3 * 4 + 2) + 1)
    assert env.action_space == core.Box(-1.0, 1.0, (2,))
    assert env.task_metric == "final_distance" and "risky_states" in env.metric_names
    m = env.mj_model
    assert (m.nq, m.nv, m.nu) == (4 * 9, 4 * 8, 4 * 2)
    obs, s = jreset(jax.random.PRNGKey(3), P_ROUGH)
    assert obs.shape == (4, 8) and env.global_state(s).shape == (env.state_dim,)
    pos, head = np.asarray(env.positions(s)), np.asarray(env.headings(s))
    goals, obst = np.asarray(s.goals), np.asarray(s.obstacles)
    assert np.abs(pos).max() <= env.spawn_half and np.abs(goals).max() <= env.spawn_half
    for i in range(4):
        near_o = obst[np.argmin(np.linalg.norm(obst - pos[i], axis=1))] - pos[i]
        others = [j for j in range(4) if j != i]
        near_r = pos[others[np.argmin([np.linalg.norm(pos[j] - pos[i]) for j in others])]] - pos[i]
        expect = np.concatenate([head[i], near_o, goals[i] - pos[i], near_r])
        np.testing.assert_allclose(np.asarray(obs[i]), expect, atol=1e-6)
    gs = np.asarray(env.global_state(s))
    np.testing.assert_allclose(gs[:8], pos.ravel(), atol=1e-6)
    np.testing.assert_allclose(gs[8:16], head.ravel(), atol=1e-6)
    assert gs[-1] == 0.0
    # the goals are the corners of a regular polygon of radius formation_radius
    centre = goals.mean(axis=0)
    np.testing.assert_allclose(
        np.linalg.norm(goals - centre, axis=1), env.formation_radius, atol=1e-5
    )


def test_rough_steps_without_nan_and_robots_rest_on_the_terrain(env, jstep, jreset):
    obs, s = jreset(jax.random.PRNGKey(5), P_ROUGH)
    assert float(s.terrain.max()) == pytest.approx(0.04, abs=1e-6)
    rng = np.random.default_rng(0)
    for k in range(30):
        obs, s, reward, *_ = jstep(
            jax.random.PRNGKey(k), s, jnp.asarray(rng.uniform(-1, 1, (4, 2)), jnp.float32), P_ROUGH
        )
        assert np.isfinite(np.asarray(obs)).all() and np.isfinite(np.asarray(reward)).all()
        gap = np.asarray(env.heights(s) - env.ground_height(s.terrain, env.positions(s)))
        # the axle stays a wheel radius above the ground: not sinking, not floating away
        assert np.all(np.abs(gap - WHEEL_RADIUS) < 0.006), gap


# ----------------------------------------------------------------------------------------------
# Wheel kinematics
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("heading", [0.0, 2.0])
def test_both_wheels_forward_drive_along_the_heading(env, jstep, heading):
    s = hand_state(env, SPREAD, [heading] * 4, SPREAD)
    steps = 20
    _, s2, _, _ = run(jstep, s, np.ones((4, 2)), P_FLAT, steps)
    d = np.asarray(env.positions(s2) - env.positions(s))
    fwd = np.array([math.cos(heading), math.sin(heading)])
    along, across = d @ fwd, d @ np.array([-fwd[1], fwd[0]])
    # ideal 20 * 0.05 s * 0.129 m/s = 0.129 m, less the spin-up of the first steps
    assert np.all(along > 0.8 * steps * DT * V_MAX) and np.all(along < 1.05 * steps * DT * V_MAX), (
        along
    )
    assert np.all(np.abs(across) < 0.1 * np.abs(along)), across
    _, s3, _, _ = run(jstep, s, -np.ones((4, 2)), P_FLAT, 10)
    assert np.all(np.asarray(env.positions(s3) - env.positions(s)) @ fwd < -0.04)


def test_opposite_wheels_turn_in_place(env, jstep):
    s = hand_state(env, SPREAD, [0.3] * 4, SPREAD)
    # right wheel forward, left backward: counter-clockwise (positive yaw); the reverse: clockwise
    _, ccw, _, _ = run(jstep, s, [[-1.0, 1.0]] * 4, P_FLAT, 4)
    _, cw, _, _ = run(jstep, s, [[1.0, -1.0]] * 4, P_FLAT, 4)
    turn_ccw, turn_cw = yaw(env, ccw) - 0.3, yaw(env, cw) - 0.3
    ideal = 4 * DT * 2 * V_MAX / (2 * 0.0265)  # 0.97 rad at full wheel speed
    assert np.all(turn_ccw > 0.4 * ideal) and np.all(turn_ccw < 1.1 * ideal), turn_ccw
    assert np.all(turn_cw < -0.4 * ideal) and np.all(turn_cw > -1.1 * ideal), turn_cw
    for st in (ccw, cw):  # in place: the centre barely moves
        assert np.abs(np.asarray(env.positions(st) - env.positions(s))).max() < 0.01


# ----------------------------------------------------------------------------------------------
# Terrain
# ----------------------------------------------------------------------------------------------


def test_terrain_height_scales_with_noise_and_is_flat_at_zero(env):
    key = jax.random.PRNGKey(7)
    t0, t1, t3 = (np.asarray(terrain_heights(key, env.grid, m)) for m in (0.0, 1.0, 3.0))
    assert np.all(t0 == 0.0)
    np.testing.assert_allclose(t3, 3.0 * t1, rtol=1e-5, atol=1e-8)
    assert t1.min() == 0.0 and t1.max() == pytest.approx(0.01) and t1.std() > 1e-3
    # per-episode terrain comes from the reset key; a fixed seed gives one map for every key
    a, b = (np.asarray(env.draw_terrain(jax.random.PRNGKey(k), make_params(2.0))) for k in (0, 1))
    assert not np.allclose(a, b)
    fa, fb = (
        np.asarray(env.draw_terrain(jax.random.PRNGKey(k), make_params(2.0, 0))) for k in (0, 1)
    )
    np.testing.assert_array_equal(fa, fb)
    # the heightfield adds a raised 2-vertex wall ring and nothing else
    # (obstacles are capsule geoms)
    hf = np.asarray(env.hfield(jnp.asarray(a)))
    assert np.all(hf[:2] == env.wall_height) and np.all(hf[:, -2:] == env.wall_height)
    np.testing.assert_array_equal(hf[2:-2, 2:-2], a[2:-2, 2:-2])


def test_obstacle_columns_stop_robots_without_tipping_them(env, jstep):
    """The obstacles are columns (capsule geoms) placed from ``state.obstacles`` each step, and
    robots driving at full speed into one with one wheel's width overlapping it slide past on their
    wheels. As raised heightfield vertices, whose sides sloped over one 3 cm cell, the same start
    flipped robot 3 over (its up axis' z fell to -0.94) and lifted it 1 cm onto
    the column's side."""
    obstacles = [[0.0, 0.4], [0.0, -0.4]]
    xy = [[-0.3, 0.46], [0.3, 0.34], [0.3, -0.46], [-0.3, -0.34]]  # centres 6 cm beside a column's
    heading = [-0.15, math.pi - 0.15, math.pi + 0.15, 0.15]
    s = hand_state(env, xy, heading, xy, obstacles)
    model = env.episode_model(env.mjx_model, s.terrain, s.obstacles)
    np.testing.assert_allclose(np.asarray(model.geom_pos[env.column_geoms, :2]), obstacles)
    nearest, lowest_up, highest = np.inf, 1.0, 0.0
    for k in range(140):  # at the columns after ~45 steps
        _, s, *_ = jstep(jax.random.PRNGKey(k), s, jnp.ones((4, 2)), P_FLAT)
        pos = np.asarray(env.positions(s))
        nearest = min(
            nearest, np.linalg.norm(pos[:, None] - np.asarray(obstacles)[None], axis=-1).min()
        )
        lowest_up = min(lowest_up, np.asarray(env.upright(s)).min())
        highest = max(highest, np.asarray(env.heights(s)).max())
    assert nearest > env.obstacle_radius + 0.025, nearest  # no robot drove into a column
    assert lowest_up > 0.98, lowest_up
    assert highest < WHEEL_RADIUS + 0.003, highest  # nobody climbed


def test_walls_stop_robots_without_tipping_them(env, jstep):
    """Robots driving at full speed into the walls, head on and at a slant, stop at the wall planes
    and stay level on their wheels. With the walls only a raised ring in the heightfield (its
    slope over one 3 cm cell), the head-on start tilted a robot 24 degrees within these 100 steps,
    and over 240 steps each start flipped robots over (results/formation_tipping/)."""
    xy = [[0.8, 0.0], [0.0, 0.8], [-0.8, 0.0], [0.0, -0.8]]
    for slant in (0.0, math.radians(45), math.radians(70)):
        heading = [slant, math.pi / 2 + slant, math.pi + slant, -math.pi / 2 + slant]
        s = hand_state(env, xy, heading, xy)
        lowest_up, highest, reach = 1.0, 0.0, 0.0
        for k in range(100):  # at the walls after ~15 steps, then pressing on them
            _, s, *_ = jstep(jax.random.PRNGKey(k), s, jnp.ones((4, 2)), P_FLAT)
            lowest_up = min(lowest_up, np.asarray(env.upright(s)).min())
            highest = max(highest, np.asarray(env.heights(s)).max())
            reach = max(reach, np.abs(np.asarray(env.positions(s))).max())
        assert lowest_up > 0.99, (slant, lowest_up)
        assert highest < WHEEL_RADIUS + 0.002, (slant, highest)  # nobody climbed the wall ring
        assert env.wall - BODY_RADIUS - 0.005 < reach < env.wall - BODY_RADIUS + 0.003, (
            slant,
            reach,
        )


@pytest.mark.slow
def test_batched_terrain_is_per_env(env):
    """``vmap`` over envs with different terrains: only ``hfield_data`` is batched, and every
    robot rides on its own env's terrain (the same as the unbatched step)."""
    keys = jax.random.split(jax.random.PRNGKey(11), 2)
    params = make_params(4.0)
    obs, s = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)
    # the same start positions in both envs: only the terrain differs
    s = s.replace(
        qpos=s.qpos.at[1].set(s.qpos[0]),
        goals=s.goals.at[1].set(s.goals[0]),
        obstacles=s.obstacles.at[1].set(s.obstacles[0]),
    )
    xy = env.positions(jax.tree_util.tree_map(lambda x: x[0], s))
    s = s.replace(
        qpos=jax.jit(jax.vmap(env.initial_qpos, in_axes=(None, None, 0)))(
            xy, jnp.zeros(4), s.terrain
        )
    )
    vstep = jax.jit(jax.vmap(env.step, in_axes=(0, 0, None, None)))
    actions = jnp.asarray([[0.6, 0.4]] * 4, jnp.float32)
    for _k in range(15):
        obs, s, *_ = vstep(keys, s, actions, params)
    for b in range(2):
        sb = jax.tree_util.tree_map(lambda x: x[b], s)
        gap = np.asarray(env.heights(sb) - env.ground_height(sb.terrain, env.positions(sb)))
        assert np.all(np.abs(gap - WHEEL_RADIUS) < 0.006), gap
    z0, z1 = (
        np.asarray(env.heights(jax.tree_util.tree_map(lambda x: x[0], s))),
        np.asarray(env.heights(jax.tree_util.tree_map(lambda x: x[1], s))),
    )
    assert np.abs(z0 - z1).max() > 0.003  # different terrains carry the robots at different heights


# ----------------------------------------------------------------------------------------------
# Group
# ----------------------------------------------------------------------------------------------


def test_group_swaps_wheels_under_reflections(env):
    g = env.group()
    assert (
        g.names == ("e", "r90", "r180", "r270", "f", "r90f", "r180f", "r270f")
        and g.discrete is False
    )
    swap = np.array([[0.0, 1.0], [1.0, 0.0]])
    for k in range(8):
        det = np.linalg.det(np.asarray(g.vec[k]))
        np.testing.assert_array_equal(np.asarray(g.action[k]), np.eye(2) if det > 0 else swap)
        np.testing.assert_array_equal(np.asarray(g.obs[k][:2, :2]), np.asarray(g.vec[k]))
    # group laws on the action representation (validate ran in build_group; check the table)
    a = np.asarray(g.action)
    for i in range(8):
        for j in range(8):
            np.testing.assert_array_equal(a[i] @ a[j], a[int(g.table[i, j])])
    assert all(np.array_equal(m, np.eye(2)) for m in np.asarray(env.group("c4").action))


def test_transform_state_moves_every_feature(env, jreset):
    group = env.group()
    _, s = jreset(jax.random.PRNGKey(2), P_ROUGH)
    s = s.replace(qvel=jax.random.normal(jax.random.PRNGKey(0), s.qvel.shape))
    for g in range(group.size):
        sg = env.transform_state(s, group, g)
        np.testing.assert_allclose(
            np.asarray(env.global_state(sg)),
            np.asarray(group.state[g] @ env.global_state(s)),
            atol=1e-5,
        )
        np.testing.assert_allclose(
            np.asarray(env.observe(sg)), np.asarray(env.observe(s) @ group.obs[g].T), atol=1e-5
        )
        np.testing.assert_array_equal(
            np.asarray(sg.terrain), np.asarray(s.terrain)
        )  # terrain stays
        back = env.transform_state(sg, group, int(group.inverse[g]))
        for a, b in ((back.qvel, s.qvel), (back.goals, s.goals)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
        qa, qb = np.asarray(back.qpos).reshape(4, 9), np.asarray(s.qpos).reshape(4, 9)
        np.testing.assert_allclose(qa[:, :3], qb[:, :3], atol=1e-5)
        np.testing.assert_allclose(
            np.abs(np.sum(qa[:, 3:7] * qb[:, 3:7], axis=1)), 1.0, atol=1e-5
        )  # same rotation
        if np.linalg.det(np.asarray(group.vec[g])) < 0:
            np.testing.assert_array_equal(
                np.asarray(sg.qvel).reshape(4, 8)[:, 6:],
                np.asarray(s.qvel).reshape(4, 8)[:, 6:][:, ::-1],
            )


def test_flat_dynamics_are_equivariant_under_every_element(env, jstep):
    """``step(g s, K_g a) ~= g step(s, a)`` on obs, global state and reward, away from walls and
    obstacle columns. MJX splits every heightfield cell along the diagonal ``y = x``, and which
    prisms report a wheel's contact depends on where the wheel sits on that grid, so even flat
    ground is exactly symmetric only under the elements that keep the diagonal (the half turn and
    the reflections across ``y = +-x``); the others differ by ~1e-3 rad of heading and ~0.1 mm of
    position after one step."""
    group = env.group()
    xy = [[-0.25, -0.2], [0.2, -0.3], [0.3, 0.25], [-0.2, 0.3]]
    goals = [[0.1, 0.0], [0.0, 0.1], [-0.1, 0.0], [0.0, -0.1]]
    s = hand_state(env, xy, [0.4, 2.0, -1.0, 3.0], goals)
    rng = np.random.default_rng(1)
    _, s, _, _ = run(jstep, s, rng.uniform(-1, 1, (4, 2)), P_FLAT, 3)  # moving, with warm start
    a = jnp.asarray(rng.uniform(-1, 1, (4, 2)), jnp.float32)
    obs, nxt, reward, *_ = jstep(jax.random.PRNGKey(0), s, a, P_FLAT)
    errors = {}
    for g in range(group.size):
        obs_g, nxt_g, reward_g, *_ = jstep(
            jax.random.PRNGKey(0), env.transform_state(s, group, g), a @ group.action[g].T, P_FLAT
        )
        e_obs = np.abs(np.asarray(obs_g) - np.asarray(obs @ group.obs[g].T)).max()
        e_state = np.abs(
            np.asarray(env.global_state(nxt_g)) - np.asarray(group.state[g] @ env.global_state(nxt))
        ).max()
        e_reward = np.abs(np.asarray(reward_g) - np.asarray(reward)).max()
        errors[group.names[g]] = (e_obs, e_state, e_reward)
        assert e_obs < 3e-3 and e_state < 3e-3 and e_reward < 2e-2, (
            group.names[g],
            errors[group.names[g]],
        )
    for name in ("e", "r180", "r90f", "r270f"):  # they keep the cell diagonal
        assert max(errors[name][:2]) < 1e-4, (name, errors[name])
    # and the actions matter: the reflected step with *unswapped* wheels is far off
    f = group.names.index("f")
    obs_f, *_ = jstep(jax.random.PRNGKey(0), env.transform_state(s, group, f), a, P_FLAT)
    assert np.abs(np.asarray(obs_f) - np.asarray(obs @ group.obs[f].T)).max() > 1e-2


# ----------------------------------------------------------------------------------------------
# Rewards and metrics
# ----------------------------------------------------------------------------------------------


def test_reward_is_centimetres_gained_toward_the_goal(env, jstep):
    # robots 0 and 1 face their goals 0.3 m ahead and drive; 2 and 3 stand still on theirs
    xy = [[-0.4, -0.4], [0.4, -0.4], [0.4, 0.3], [-0.4, 0.3]]
    goals = [[-0.1, -0.4], [0.4, -0.1], [0.4, 0.3], [-0.4, 0.3]]
    s = hand_state(env, xy, [0.0, math.pi / 2, 0.0, 0.0], goals)
    steps = 20
    _, s2, rewards, _ = run(
        jstep, s, [[1.0, 1.0], [1.0, 1.0], [0.0, 0.0], [0.0, 0.0]], P_FLAT, steps
    )
    total = np.asarray(rewards.sum(axis=0))
    d0, d1 = np.asarray(env.goal_distance(s)), np.asarray(env.goal_distance(s2))
    np.testing.assert_allclose(total, 100.0 * (d0 - d1), atol=1e-3)  # the sum telescopes
    assert np.all(total[:2] > 0.8 * 100 * steps * DT * V_MAX) and np.all(
        total[:2] < 1.05 * 100 * steps * DT * V_MAX
    )
    assert np.all(np.abs(total[2:]) < 0.2)


def test_keepout_penalty_and_metrics(env, jstep):
    # robot 0 stands 0.1 m from obstacle 0 (inside the 0.15 m keep-out, clear of the column);
    # robots 1 and 2 stand 0.1 m apart (a gap of 3 cm < 5 cm: risky); robot 3 on its goal
    obstacles = [[-0.5, -0.5], [0.6, 0.6]]
    xy = [[-0.4, -0.5], [0.1, 0.0], [0.2, 0.0], [-0.3, 0.5]]
    goals = [[-0.4, -0.5], [0.1, 0.0], [0.2, 0.0], [-0.3, 0.5]]
    s = hand_state(env, xy, [0.0] * 4, goals, obstacles)
    zero = jnp.zeros((4, 2))
    obs, s1, reward, term, trunc, info = jstep(jax.random.PRNGKey(0), s, zero, P_FLAT)
    np.testing.assert_allclose(np.asarray(reward), [-0.35, 0.0, 0.0, 0.0], atol=0.05)
    m = {k: float(v) for k, v in info["metrics"].items()}
    assert m["obstacle_violations"] == 1 and m["risky_states"] == 1
    assert (
        m["final_distance"] == 0
        and m["formation_reached"] == 0
        and not bool(trunc)
        and not bool(term)
    )
    # on the last step every robot is on its goal: formation reached, final distance ~0
    last = s.replace(t=jnp.asarray(env.max_steps - 1, jnp.int32))
    _, _, _, term, trunc, info = jstep(jax.random.PRNGKey(0), last, zero, P_FLAT)
    assert bool(trunc) and not bool(term)
    assert (
        float(info["metrics"]["formation_reached"]) == 1
        and float(info["metrics"]["final_distance"]) < 0.005
    )
    assert float(info["metrics"]["tipped_robots"]) == 0
    # robot 3 lying on its side (a quarter turn about its axle's normal, lifted clear of the
    # ground): tipped at the episode's end, and only counted there
    q = (
        last.qpos.reshape(4, -1)
        .at[3, 2]
        .add(0.03)
        .at[3, 3:7]
        .set([math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0])
    )
    fallen = last.replace(qpos=q.reshape(-1))
    np.testing.assert_allclose(np.asarray(env.upright(fallen)), [1, 1, 1, 0], atol=1e-6)
    _, _, _, _, _, info = jstep(jax.random.PRNGKey(0), fallen, zero, P_FLAT)
    assert float(info["metrics"]["tipped_robots"]) == 1
    _, _, _, _, _, info = jstep(
        jax.random.PRNGKey(0), fallen.replace(t=jnp.asarray(0, jnp.int32)), zero, P_FLAT
    )
    assert float(info["metrics"]["tipped_robots"]) == 0
    # the same robots moved 0.2 m off their goals: not reached, final distance 0.2
    off = hand_state(
        env, np.asarray(xy) + [0.0, 0.2], [0.0] * 4, goals, obstacles, t=env.max_steps - 1
    )
    _, _, _, _, _, info = jstep(jax.random.PRNGKey(0), off, zero, P_FLAT)
    assert float(info["metrics"]["formation_reached"]) == 0
    assert float(info["metrics"]["final_distance"]) == pytest.approx(0.2, abs=0.005)


# ----------------------------------------------------------------------------------------------
# Registry and bad input
# ----------------------------------------------------------------------------------------------


def test_registry_kwargs_and_bad_input():
    assert "formation" in core.available()
    e = core.make(
        "formation", n_agents=3, n_obstacles=1, max_steps=50, noise=1.5, terrain_seed=4, group="c4"
    )
    assert (e.n_agents, e.n_obstacles, e.max_steps, e.group_name, e.state_dim) == (
        3,
        1,
        50,
        "c4",
        2 * 10 + 1,
    )
    assert float(e.default_params().noise) == 1.5 and int(e.default_params().terrain_seed) == 4
    with pytest.raises(ValueError, match="no option wheels"):
        core.make("formation", wheels=3)
    with pytest.raises(ValueError, match="noise"):
        core.make("formation", noise=-1.0)
    with pytest.raises(ValueError, match="n_agents"):
        core.make("formation", n_agents=0)
    with pytest.raises(GroupError, match="unknown group"):
        core.make("formation", group="c3")
    with pytest.raises(ValueError, match="solver must be Newton or CG"):
        FormationChange(solver="PGS")
    with pytest.raises(ValueError, match="max_contact_points must be >= 1"):
        FormationChange(max_contact_points=0)
    limited = FormationChange(max_contact_points=16, solver="CG").mj_model  # MuJoCo reads both
    assert list(limited.numeric_data) == [16] and limited.opt.solver == 1  # mjSOL_CG
    from pse_jax.experiment import compose

    conf = compose(["env=formation"])  # the env's options, and its own default budget
    cfg = dict(conf["env"])
    cfg.pop("name")
    assert isinstance(core.make("formation", **cfg), FormationChange)
    assert conf["total_steps"] < 200_000 and conf["seeds"] >= 1
    assert (
        compose(["env=formation", "total_steps=1000"])["total_steps"] == 1000
    )  # the command line wins
    labels = [label for label, _, _ in core.make("formation").noise_sweeps([0.0, 2.0])]
    assert len(labels) == 2


def test_without_mujoco_the_registry_works_and_make_names_the_extra(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda n, *a: None if n.split(".")[0] == "mujoco" else real(n, *a),
    )
    monkeypatch.setitem(sys.modules, "mujoco", None)
    monkeypatch.setitem(sys.modules, "mujoco.mjx", None)
    assert "formation" in core.registered() and "formation" not in core.available()
    with pytest.raises(ImportError, match=r'pip install -e "\.\[mjx\]"'):
        core.make("formation")
    assert 'pip install -e ".[mjx]"' in MJX_EXTRA_HINT


# ----------------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_render_episode_writes_a_gif(env, tmp_path):
    pytest.importorskip("matplotlib")
    from PIL import Image

    from envs.formation.render import greedy_policy, render_episode

    path = tmp_path / "episode.gif"
    rewards = render_episode(
        env, make_params(2.0), greedy_policy, jax.random.PRNGKey(0), path, steps=40, max_frames=8
    )
    assert rewards.shape == (40, 4) and np.isfinite(rewards).all()
    assert rewards.sum() > 0  # the greedy policy gets closer to the goals
    with Image.open(path) as im:
        assert im.format == "GIF" and im.n_frames == 8


@pytest.mark.slow
def test_two_policies_side_by_side_on_the_same_start(env, tmp_path):
    """render --compare / --frames for formation: both episodes start alike; the GIF has a panel
    per policy, the strip a row per policy."""
    pytest.importorskip("matplotlib")
    from PIL import Image

    from envs.formation import render as fr

    key, params = jax.random.PRNGKey(3), make_params(2.0)
    a = fr.episode(env, params, fr.greedy_policy, key, steps=20)
    b = fr.episode(env, params, fr.random_policy, key, steps=20)
    np.testing.assert_array_equal(a.pos[0], b.pos[0])
    np.testing.assert_array_equal(a.goals, b.goals)
    assert not np.array_equal(a.pos[-1], b.pos[-1])
    fr.save_movie(env, [("greedy: ", a)], tmp_path / "one.gif", max_frames=5)
    fr.save_movie(env, [("greedy: ", a), ("random: ", b)], tmp_path / "two.gif", max_frames=5)
    with Image.open(tmp_path / "one.gif") as one, Image.open(tmp_path / "two.gif") as two:
        assert two.n_frames == one.n_frames == 5
        assert (
            two.size[0] == pytest.approx(2 * one.size[0], rel=0.05) and two.size[1] == one.size[1]
        )
    fr.save_strip(env, [("greedy: ", a)], tmp_path / "row.png", frames=4)
    fr.save_strip(env, [("greedy: ", a), ("random: ", b)], tmp_path / "rows.png", frames=4)
    with Image.open(tmp_path / "row.png") as row, Image.open(tmp_path / "rows.png") as rows:
        assert rows.size[0] == row.size[0] and rows.size[1] == pytest.approx(
            2 * row.size[1], rel=0.1
        )


def test_terrain_mesh_is_the_heightfield_with_upward_triangles(env):
    """brax's viewer draws no heightfields: the page's mesh has a vertex per hfield sample, at the
    sample's x (column) and y (row), and every triangle faces up (counter-clockwise
    seen from above)."""
    from envs.formation.brax import terrain_mesh

    n = env.grid
    hfield = np.random.default_rng(0).uniform(0.0, 0.05, (n, n))
    vert, face = terrain_mesh(env, hfield)
    assert vert.shape == (n * n, 3) and face.shape == (2 * (n - 1) ** 2, 3)
    c = env.vertex_coords()
    row, col = 5, 9
    np.testing.assert_allclose(vert[row * n + col], [c[col], c[row], hfield[row, col]])
    a, b, d = (vert[face[:, k], :2] for k in range(3))
    up = (b - a)[:, 0] * (d - a)[:, 1] - (b - a)[:, 1] * (d - a)[:, 0]
    assert (up > 0).all()
    assert np.unique(np.sort(face, axis=1), axis=0).shape[0] == face.shape[0]  # no triangle twice


def _page_scene(text: str) -> dict:
    """The system JSON that a brax viewer page embeds (base64 of zlib)."""
    import base64
    import json
    import re
    import zlib

    blob = re.search(r'var system = "([A-Za-z0-9+/=]+)"', text).group(1)
    return json.loads(zlib.decompress(base64.b64decode(blob)))


@pytest.fixture(scope="module")
def greedy_episode(env):
    from envs.formation import render as fr

    return fr.episode(env, make_params(2.0), fr.greedy_policy, jax.random.PRNGKey(0), steps=20)


@pytest.mark.slow
def test_brax_page_plays_the_episode_on_its_terrain(env, greedy_episode, tmp_path):
    """``render --out x.html``'s page: one frame per step, each robot's body where the episode put
    it, the heightfield as a mesh (walls included), the columns at the episode's obstacles, a goal
    sphere per robot."""
    pytest.importorskip("brax")
    from envs.formation.brax import save_page

    ep = greedy_episode
    save_page(env, ep, tmp_path / "episode.html")
    scene = _page_scene((tmp_path / "episode.html").read_text())
    frames = scene["states"]["x"]
    assert len(frames) == ep.steps + 1
    robot = [scene["link_names"].index(f"robot{i}") for i in range(env.n_agents)]
    pos = np.array([f["pos"] for f in frames])[:, robot]  # [T, n, 3]
    np.testing.assert_allclose(pos[..., :2], ep.pos, atol=1e-5)
    world = scene["geoms"]["world"]
    assert not {"HeightMap", "Plane"} & {g["name"] for g in world}
    mesh = next(g for g in world if g["name"] == "Mesh")
    heights = np.array(mesh["vert"])[:, 2]
    assert len(mesh["vert"]) == env.grid**2 and heights.max() == pytest.approx(env.wall_height)
    np.testing.assert_allclose(heights, ep.hfield.ravel(), atol=1e-5)
    goals = [g for g in world if g["name"] == "Sphere"]
    np.testing.assert_allclose([g["pos"][:2] for g in goals], ep.goals, atol=1e-6)
    columns = [g for g in world if g["name"] == "Capsule"]
    np.testing.assert_allclose([g["pos"][:2] for g in columns], ep.obstacles, atol=1e-6)
    assert all(g["size"][:2] == [env.obstacle_radius, env.wall_height] for g in columns)


@pytest.mark.slow
def test_brax_page_draws_in_headless_chromium(env, greedy_episode, tmp_path):
    """Open the page in headless Chromium, its scripts served from a local copy, and screenshot it:
    the WebGL canvas shows the arena, not only the empty background. Needs Chromium
    (``/usr/bin/chromium``) and npm (for three.js and the page's other scripts): skipped without."""
    import functools
    import http.server
    import re
    import shutil
    import threading

    pytest.importorskip("brax")
    from PIL import Image

    chromium, npm = shutil.which("chromium"), shutil.which("npm")
    if not (chromium and npm):
        pytest.skip("needs chromium and npm")
    from envs.formation.brax import page

    packages = {
        "three": "0.150.1",
        "lil-gui": "0.18.0",
        "pako": "2.1.0",
        "es-module-shims": "1.6.3",
    }
    if subprocess.run(
        [npm, "install", "--silent", "--prefix", str(tmp_path)]
        + [f"{k}@{v}" for k, v in packages.items()],
        capture_output=True,
        timeout=300,
    ).returncode:
        pytest.skip("npm could not install three.js")
    import brax

    shutil.copytree(Path(brax.__file__).parent / "visualizer" / "js", tmp_path / "brax")
    local = {
        "https://unpkg.com/es-module-shims@1.6.3/dist/": "/node_modules/es-module-shims/dist/",
        "https://unpkg.com/three@0.150.1/": "/node_modules/three/",
        "https://cdn.jsdelivr.net/npm/lil-gui@0.18.0/+esm": (
            "/node_modules/lil-gui/dist/lil-gui.esm.js"
        ),
        "https://unpkg.com/pako@2.1.0/": "/node_modules/pako/",
    }
    text = page(env, greedy_episode)
    for url, path in local.items():
        assert url in text
        text = text.replace(url, path)
    text = re.sub(
        r"https://cdn\.jsdelivr\.net/gh/google/brax@[^\"]+/js/viewer\.js", "/brax/viewer.js", text
    )
    assert "https://" not in text
    (tmp_path / "episode.html").write_text(text)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        shot = tmp_path / "shot.png"
        subprocess.run(
            [
                chromium,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                f"--user-data-dir={tmp_path / 'profile'}",
                "--window-size=800,600",
                "--virtual-time-budget=8000",
                f"--screenshot={shot}",
                f"http://127.0.0.1:{server.server_address[1]}/episode.html",
            ],
            capture_output=True,
            timeout=120,
            check=True,
        )
    finally:
        server.shutdown()
    with Image.open(shot) as im:
        below_menu = np.asarray(im.convert("RGB")).astype(int)[
            40:
        ]  # the viewer's menu bar is on top
    background = np.median(below_menu.reshape(-1, 3), axis=0)
    drawn = (np.abs(below_menu - background).max(axis=-1) > 10).mean()
    assert drawn > 0.005, drawn  # the arena covers ~2 % of the default view; an empty scene 0


# ----------------------------------------------------------------------------------------------
# Slow: long random rollouts, the batched-Cholesky hang
# ----------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_long_random_rollouts_on_the_roughest_terrain_have_no_nan():
    env = core.make("formation", noise=max(FormationChange.noise_levels), max_steps=1000)
    params = env.default_params()
    batch, steps = 64, 300
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    _, s = jax.vmap(env.reset, in_axes=(0, None))(keys, params)

    def roll(s, key):
        def body(s, k):
            a = jax.random.uniform(k, (batch, env.n_agents, 2), minval=-1, maxval=1)
            obs, s, r, *_ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k, batch), s, a, params
            )
            q = s.qpos.reshape(batch, env.n_agents, 9)
            up = jax.vmap(env.upright)(s)
            gap = q[..., 2] - jax.vmap(env.ground_height)(s.terrain, q[..., :2]) - WHEEL_RADIUS
            bad = ~jnp.isfinite(obs).all() | ~jnp.isfinite(r).all()
            return s, (bad, up.min(), jnp.abs(q[..., :2]).max(), jnp.abs(gap).max())

        return jax.lax.scan(body, s, jax.random.split(key, steps))

    s, (bad, up, reach, gap) = jax.jit(roll)(s, jax.random.PRNGKey(1))
    assert not bool(bad.any()) and np.isfinite(np.asarray(s.qpos)).all()
    # a robot set down level on a 4 cm slope may rock as it settles (one of 256 leaned 27 degrees,
    # its axle 8 mm off, at its third step in jaxlib 0.9.2, then stood at 3 degrees): from the
    # sixth step on nobody leans like a tipped robot and every axle rides a wheel radius above the
    # terrain; before it, nobody leans past 45 degrees
    settle = 5
    assert float(up[settle:].min()) > TIPPED_UP_Z and float(up.min()) > 0.7
    assert float(gap[settle:].max()) < 0.005
    assert float(reach.max()) < env.wall - BODY_RADIUS + 0.003  # the walls hold


@pytest.mark.slow
def test_batched_mjx_step_does_not_hang():
    """jax/jaxlib 0.10.x on 2 CPU cores hung forever in ``jit(vmap(mjx.step))`` at batch >= 32
    (batched LAPACK Cholesky); run it in a subprocess and fail, not hang, on a timeout."""
    code = textwrap.dedent("""
        import jax, jax.numpy as jnp
        from mujoco import mjx
        from envs import core
        env = core.make("formation")
        model = env.mjx_model
        data = jax.vmap(lambda _: mjx.make_data(model))(jnp.arange(64))
        data = jax.jit(jax.vmap(mjx.step, in_axes=(None, 0)))(model, data)
        assert bool(jnp.isfinite(data.qpos).all())
        print("ok", data.qpos.shape)
    """)
    try:
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT
        )
    except subprocess.TimeoutExpired:
        pytest.fail(
            "jit(vmap(mjx.step)) at batch 64 did not finish in 300 s: the batched-Cholesky hang is "
            "back"
        )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "ok (64, 36)" in out.stdout


@pytest.mark.slow
@pytest.mark.timeout(
    1800
)  # six MJX compiles (train, yardstick, render, strip, evaluate): ~7 min alone
def test_training_smoke_and_render_from_a_checkpoint(tmp_path):
    """PSE-MAPPO trains on formation from the CLI (50-step episodes: most of the time is MJX
    compiles); the checkpoint renders as a GIF and evaluate reads the run's own time limit."""
    import csv
    import json

    from pse_jax.render import main as render
    from pse_jax.train import main as train

    out = tmp_path / "run"
    args = [
        "env=formation",
        "env.max_steps=50",
        "total_steps=40",
        "seeds=1",
        "alg.num_envs=2",
        "alg.rollout_len=20",
        "alg.update_epochs=1",
        "alg.hidden=[16,16]",
        "log_every=1",
        "progress=false",
        f"out={out}",
    ]
    assert train(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env"] == "formation" and summary["updates"] == 1
    assert "final_distance" in summary["final"] and summary["random_policy"]["final_distance"] > 0
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert (
        len(rows) == 1
        and np.isfinite(float(rows[0]["pg_loss"]))
        and float(rows[0]["consistency"]) > 0
    )
    gif = tmp_path / "episode.gif"
    assert render([str(out), "--out", str(gif)]) == 0
    assert gif.stat().st_size > 0
    if importlib.util.find_spec("brax") is not None:
        page = tmp_path / "episode.html"
        assert render([str(out), "--out", str(page)]) == 0
        assert len(_page_scene(page.read_text())["states"]["x"]) == 51  # 50 steps and the start
    assert render([str(tmp_path)]) == 2  # not a run folder
    strip = tmp_path / "strip.png"
    assert render([str(out), "--compare", str(out), "--frames", "3", "--out", str(strip)]) == 0
    assert strip.stat().st_size > 0
    # evaluate reports the risky-state rate: risky steps over the episode's steps, per seed
    from pse_jax.evaluate import evaluate

    record = evaluate(out, episodes=2)
    rate, count, length = (
        record["per_seed"][k][0] for k in ("risky_states_rate", "risky_states", "episode_length")
    )
    assert length == 50 and 0.0 <= rate <= 1.0  # the run's own time limit
    assert rate == pytest.approx(count / length)


def test_time_limit_and_baseline_batch_follow_the_scripted_measurement():
    """20 s episodes (the farthest robot needs up to ~11 s in a straight line, docs/design.md §11)
    and a 16-env random yardstick, also seen through the QMIX action grid."""
    from envs.discretised import Discretised

    env = core.make("formation")
    assert env.max_steps * 0.05 == pytest.approx(20.0)
    assert env.random_baseline_envs == 16 == Discretised(env, 0.2).random_baseline_envs
    assert core.make("wildlife").random_baseline_envs == 64


@pytest.mark.slow  # one MJX compile of 64 envs
def test_robots_driving_off_a_rough_map_stay_upright():
    """64 episodes on the fixed 2 cm map, every robot turning toward its goal and driving from
    the first step: none tips over in 10 steps (from a 2 mm start clearance, 8 of 256 did)."""
    from envs.formation import OBS_GOAL, OBS_HEADING, make_params

    env, params, n = core.make("formation"), make_params(2.0, 0), 64

    def drive(obs):  # turn toward the goal, drive when facing it (benchmarks/formation_scripted.py)
        heading, goal = obs[..., OBS_HEADING], obs[..., OBS_GOAL]
        err = jnp.arctan2(
            heading[..., 0] * goal[..., 1] - heading[..., 1] * goal[..., 0],
            (heading * goal).sum(-1),
        )
        turn, forward = jnp.clip(2.0 * err, -1, 1), jnp.maximum(jnp.cos(err), 0.0)
        return jnp.clip(jnp.stack([forward - turn, forward + turn], -1), -1, 1)

    @jax.jit
    def lowest_up(keys):
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)

        def body(carry, k):
            obs, state = carry
            obs, state, *_ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(k, n), state, drive(obs), params
            )
            q = state.qpos.reshape(n, env.n_agents, 9)
            return (obs, state), 1 - 2 * (q[..., 4] ** 2 + q[..., 5] ** 2)  # the chassis' up-axis z

        return jax.lax.scan(body, (obs, state), jax.random.split(jax.random.PRNGKey(1), 10))[
            1
        ].min()

    assert float(lowest_up(jax.random.split(jax.random.PRNGKey(0), n))) > 0.5
