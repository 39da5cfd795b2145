"""Formation change (supplement §3, §4.3): e-puck robots drive to the places of a goal formation
on a Perlin-noise heightfield, simulated with MuJoCo MJX.

Each robot is a free chassis with two wheel spheres on hinge joints driven by velocity
actuators, and two small frictionless caster spheres in front of and behind the axle; wheels and
casters touch the heightfield (the terrain). The obstacles are vertical columns (capsules whose
straight side spans the robots' height) that the chassis and the wheels bump into; the arena's
walls are four vertical planes that stop the chassis before a wheel reaches the wall ring drawn
in the heightfield. Units
are metres and seconds; a control step is 0.05 s.

Observation of robot i, in the arena frame, 8 numbers: ``(cos, sin)`` of its heading, the offset
to the nearest obstacle centre, the offset to its own goal, the offset to the nearest other robot
(4 ``Vec2`` blocks). Global state: ``[positions (2n), headings (cos, sin) (2n), goals (2n),
obstacle centres (2 n_obstacles), t / max_steps]``. Actions: ``[n, 2]`` in ``[-1, 1]``, (left,
right) wheel speed as a fraction of ``MAX_WHEEL_SPEED``. Reward (eqs. 6-8): centimetres gained
toward the own goal, minus ``avoid_penalty`` (0.35) on a step that ends in an
obstacle's keep-out zone.

The env state keeps ``qpos``, ``qvel`` and the solver warm start (not the whole ``mjx.Data``);
``transform_state`` moves positions, orientations, velocities, goals and obstacles, and swaps the
wheels under reflections (a mirrored left wheel is the right one); each step places the
obstacle columns at ``state.obstacles``. The heightfield is not moved: it is what breaks the
symmetry. The decisions the paper leaves open (arena, obstacles, goals, terrain, physics
settings, risky states) are in ``docs/design.md`` §11.

Requires the ``mjx`` extra (``pip install -e ".[mjx]"``); mujoco is imported when the env is made.

This module holds the params and state, the ``FormationChange`` dataclass (options, spaces,
sampling of obstacles, goals and starts, reset, physics, step, rewards and metrics, observations)
and the registry's factory ``make_formation``; the MuJoCo model, the terrain and the symmetry are
the mixins of ``model.py``, ``terrain.py`` and ``symmetry.py``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import Box, Environment, run_defaults, stack_params
from envs.formation.model import (
    BODY_RADIUS,
    MAX_WHEEL_SPEED,
    QPOS_PER_ROBOT,
    TIPPED_UP_Z,
    WHEEL_RADIUS,
    FormationModel,
    _import_mjx,
)
from envs.formation.symmetry import FormationSymmetry
from envs.formation.terrain import FormationTerrain
from pse_jax.errors import ConfigError
from pse_jax.symmetry import planar_group

# where the parts of a robot's observation sit (``observe``; ``obs_layout`` names them)
OBS_HEADING, OBS_OBSTACLE, OBS_GOAL, OBS_ROBOT = slice(0, 2), slice(2, 4), slice(4, 6), slice(6, 8)


# ----------------------------------------------------------------------------------------------
# Params and state
# ----------------------------------------------------------------------------------------------


@struct.dataclass
class FormationParams:
    noise: jax.Array  # peak terrain height in centimetres (0 = flat)
    terrain_seed: jax.Array  # int32; < 0: a new terrain every episode, else this fixed map


def make_params(noise: float = 0.0, terrain_seed: int | None = None) -> FormationParams:
    if noise < 0:
        raise ConfigError(f"formation noise (terrain height, cm) must be >= 0, got {noise}")
    seed = -1 if terrain_seed is None else int(terrain_seed)
    return FormationParams(
        noise=jnp.asarray(noise, jnp.float32), terrain_seed=jnp.asarray(seed, jnp.int32)
    )


@struct.dataclass
class FormationState:
    qpos: jax.Array  # (nq,)
    qvel: jax.Array  # (nv,)
    qacc_warmstart: jax.Array  # (nv,)
    terrain: jax.Array  # (grid, grid) heights in metres, [row = y, col = x]
    goals: jax.Array  # (n_agents, 2)
    obstacles: jax.Array  # (n_obstacles, 2)
    t: jax.Array


# ----------------------------------------------------------------------------------------------
# The environment
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FormationChange(FormationModel, FormationTerrain, FormationSymmetry, Environment):
    """N e-puck robots on a heightfield reach the corners of a goal formation (see module doc)."""

    n_agents: int = 4
    n_obstacles: int = 2
    # 20 s: at 10 s the farthest robot of 31 % of episodes cannot reach its goal even at full speed
    # in a straight line (benchmarks/formation_scripted.py, docs/design.md §11)
    max_steps: int = 400
    random_baseline_envs = 16  # the random-policy yardstick's batch: MJX steps are costly on a CPU
    noise: float = 0.0
    terrain_seed: int | None = None
    group_name: str = "d4"
    grid: int = 64  # heightfield vertices per side
    half_width: float = 1.0  # metres
    wall_height: float = 0.1
    obstacle_radius: float = 0.05
    avoid_radius: float = 0.15
    avoid_penalty: float = 0.35
    distance_scale: float = 100.0
    formation_radius: float = 0.25
    spawn_half: float = 0.8  # starts and goals lie in [-spawn_half, spawn_half]^2
    goal_tolerance: float = 0.05
    risky_gap: float = 0.05
    substeps: int = 5
    timestep: float = 0.01
    solver_iterations: int = 4
    ls_iterations: int = 8
    solver: str = "Newton"  # or "CG"
    # MJX keeps the deepest this-many contacts per friction dimension over the whole scene (None:
    # all); a cap is one budget shared by all robots: at 16, a robot pressed against a wall took a
    # spinning robot's wheel contacts 0.74 m away and flipped it (docs/design.md §11),
    # so none is the default
    max_contact_points: int | None = None
    candidates: int = 16
    # metres from the highest ground under a robot to its wheels at reset: from 2 mm, float32 MJX
    # tipped 8 of 256 robots driving off a 2 cm map in their first steps (docs/design.md §11)
    start_clearance: float = 0.0005

    metric_names = (
        "final_distance",
        "formation_reached",
        "risky_states",
        "obstacle_violations",
        "tipped_robots",
    )
    task_metric = "final_distance"

    def metric_bounds(self):
        counts = ("risky_states", "obstacle_violations")
        return {
            "final_distance": (0, None),
            "formation_reached": (0, 1),
            "tipped_robots": (0, self.n_agents),
            **{k: (0, None) for k in counts},
        }

    rate_metrics = (
        "risky_states",
    )  # the supplement's risky-state rate: share of steps with two robots < 5 cm apart
    noise_levels = (0.0, 0.5, 1.0, 2.0, 4.0)
    param_fields = ("noise", "terrain_seed")

    def __post_init__(self):
        if self.n_agents < 1:
            raise ConfigError(f"n_agents must be >= 1, got {self.n_agents}")
        if self.n_obstacles < 0:
            raise ConfigError(f"n_obstacles must be >= 0, got {self.n_obstacles}")
        if self.max_steps < 1:
            raise ConfigError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.grid < 8:
            raise ConfigError(f"grid must be >= 8 vertices per side, got {self.grid}")
        if self.spawn_half + BODY_RADIUS >= self.wall:
            raise ConfigError("spawn_half leaves no room between the spawn square and the wall")
        if self.formation_radius >= self.spawn_half:
            raise ConfigError("formation_radius must be smaller than spawn_half")
        if self.substeps < 1:
            raise ConfigError(f"substeps must be >= 1, got {self.substeps}")
        if self.solver not in ("Newton", "CG"):
            raise ConfigError(f"solver must be Newton or CG, got {self.solver!r}")
        if self.max_contact_points is not None and self.max_contact_points < 1:
            raise ConfigError(
                f"max_contact_points must be >= 1 (or null: all), got {self.max_contact_points}"
            )
        planar_group(self.group_name)
        make_params(self.noise, self.terrain_seed)
        _import_mjx()  # a clear error now rather than at the first step

    # ------------------------------------------------------------------ spaces and params
    @property
    def action_space(self) -> Box:
        return Box(-1.0, 1.0, (2,))

    @property
    def obs_dim(self) -> int:
        return 8

    @property
    def state_dim(self) -> int:
        return 2 * (3 * self.n_agents + self.n_obstacles) + 1

    def default_params(self) -> FormationParams:
        return make_params(self.noise, self.terrain_seed)

    def noise_sweeps(self, levels):
        for m in levels:
            make_params(m)
        return [
            (
                "fixed terrain (seed 0), peak height m cm",
                self,
                stack_params([make_params(m, 0) for m in levels]),
            ),
            (
                "terrain redrawn each episode (symmetric in distribution)",
                self,
                stack_params([make_params(m, None) for m in levels]),
            ),
        ]

    # ------------------------------------------------------------------ sampling
    def _first_fit(self, draws, ok):
        """The first candidate (axis 0) whose ``ok`` holds, else the last one."""
        pick = jnp.where(ok.any(), jnp.argmax(ok), ok.shape[0] - 1)
        return jax.tree_util.tree_map(lambda x: x[pick], draws)

    def sample_obstacles(self, key):
        lim = self.spawn_half - self.obstacle_radius
        draws = jax.random.uniform(
            key, (self.n_obstacles, self.candidates, 2), minval=-lim, maxval=lim
        )
        placed = jnp.zeros((self.n_obstacles, 2))
        for j in range(self.n_obstacles):
            d = jnp.linalg.norm(draws[j][:, None] - placed[None, :j], axis=-1)
            ok = (d >= 2 * self.avoid_radius).all(axis=1)
            placed = placed.at[j].set(self._first_fit(draws[j], ok))
        return placed

    def _clear_of(self, points, obstacles, reach):
        if not self.n_obstacles:
            return jnp.ones(points.shape[:-1], bool)
        d = jnp.linalg.norm(points[..., None, :] - obstacles, axis=-1)
        return (d >= reach).all(axis=-1)

    def sample_goals(self, key, obstacles):
        """Corners of a regular polygon: uniform centre, rotation and winding (see module doc)."""
        k_c, k_a, k_s = jax.random.split(key, 3)
        lim = self.spawn_half - self.formation_radius
        centre = jax.random.uniform(k_c, (self.candidates, 2), minval=-lim, maxval=lim)
        angle = jax.random.uniform(k_a, (self.candidates,), maxval=2 * math.pi)
        wind = jnp.where(jax.random.bernoulli(k_s, 0.5, (self.candidates,)), 1.0, -1.0)
        phase = angle[:, None] + wind[:, None] * (
            2 * math.pi * jnp.arange(self.n_agents) / self.n_agents
        )
        corners = centre[:, None] + self.formation_radius * jnp.stack(
            [jnp.cos(phase), jnp.sin(phase)], -1
        )
        if self.n_agents == 1:
            corners = centre[:, None]
        ok = self._clear_of(corners, obstacles, self.avoid_radius).all(axis=1)
        return self._first_fit(corners, ok)

    def sample_starts(self, key, obstacles):
        lim = self.spawn_half
        draws = jax.random.uniform(
            key, (self.n_agents, self.candidates, 2), minval=-lim, maxval=lim
        )
        placed = jnp.zeros((self.n_agents, 2))
        reach = self.obstacle_radius + BODY_RADIUS + 2 * self.cell
        for i in range(self.n_agents):
            d = jnp.linalg.norm(draws[i][:, None] - placed[None, :i], axis=-1)
            ok = (d >= 2 * BODY_RADIUS + self.risky_gap).all(axis=1) & self._clear_of(
                draws[i], obstacles, reach
            )
            placed = placed.at[i].set(self._first_fit(draws[i], ok))
        return placed

    def initial_qpos(self, xy, heading, terrain):
        """Robots standing on the terrain (wheel bottoms just above it), wheels at angle 0."""
        # the highest vertex under the robot's footprint, so no wheel starts inside the ground
        offsets = (
            jnp.asarray([[dx, dy] for dx in (-1, 0, 1) for dy in (-1, 0, 1)], jnp.float32)
            * BODY_RADIUS
        )
        ground = jax.vmap(lambda o: self.ground_height(terrain, xy + o))(offsets).max(axis=0)
        z = ground + WHEEL_RADIUS + self.start_clearance
        quat = jnp.stack(
            [
                jnp.cos(heading / 2),
                jnp.zeros_like(heading),
                jnp.zeros_like(heading),
                jnp.sin(heading / 2),
            ],
            -1,
        )
        per = jnp.concatenate([xy, z[:, None], quat, jnp.zeros((self.n_agents, 2))], axis=1)
        return per.reshape(-1)

    # ------------------------------------------------------------------ reset / step
    def reset(self, key, params: FormationParams):
        k_t, k_o, k_g, k_s, k_h = jax.random.split(key, 5)
        terrain = self.draw_terrain(k_t, params)
        obstacles = self.sample_obstacles(k_o)
        goals = self.sample_goals(k_g, obstacles)
        starts = self.sample_starts(k_s, obstacles)
        heading = jax.random.uniform(k_h, (self.n_agents,), maxval=2 * math.pi)
        nv = self.mj_model.nv
        state = FormationState(
            qpos=self.initial_qpos(starts, heading, terrain),
            qvel=jnp.zeros((nv,)),
            qacc_warmstart=jnp.zeros((nv,)),
            terrain=terrain,
            goals=goals,
            obstacles=obstacles,
            t=jnp.zeros((), jnp.int32),
        )
        return self.observe(state), state

    def physics(self, state: FormationState, actions):
        """``substeps`` MJX steps with wheel speeds ``actions * MAX_WHEEL_SPEED``."""
        _, mjx = _import_mjx()
        model, data0 = self._mjx
        model = self.episode_model(model, state.terrain, state.obstacles)
        ctrl = jnp.clip(actions, -1.0, 1.0).reshape(-1) * MAX_WHEEL_SPEED
        data = data0.replace(
            qpos=state.qpos, qvel=state.qvel, qacc_warmstart=state.qacc_warmstart, ctrl=ctrl
        )

        def sub(d, _):
            return mjx.step(model, d), None

        data, _ = jax.lax.scan(sub, data, None, self.substeps)
        return state.replace(qpos=data.qpos, qvel=data.qvel, qacc_warmstart=data.qacc_warmstart)

    def step(self, key, state: FormationState, actions, params: FormationParams):
        moved = self.physics(state, actions)
        t = state.t + 1
        moved = moved.replace(t=t)
        d_prev = self.goal_distance(state)
        d_now = self.goal_distance(moved)
        inside = self.inside_keepout(moved)
        reward = self.distance_scale * (d_prev - d_now) - self.avoid_penalty * inside
        last = t >= self.max_steps
        metrics = {
            "final_distance": jnp.where(last, d_now.mean(), 0.0),
            "formation_reached": jnp.where(last, (d_now < self.goal_tolerance).all(), False).astype(
                jnp.float32
            ),
            "risky_states": self.risky(moved).astype(jnp.float32),
            "obstacle_violations": inside.sum().astype(jnp.float32),
            "tipped_robots": jnp.where(last, (self.upright(moved) < TIPPED_UP_Z).sum(), 0).astype(
                jnp.float32
            ),
        }
        terminated = jnp.zeros((), bool)
        return (
            self.observe(moved),
            moved,
            reward.astype(jnp.float32),
            terminated,
            last,
            {"metrics": metrics},
        )

    # ------------------------------------------------------------------ features
    def positions(self, state) -> jax.Array:
        return state.qpos.reshape(self.n_agents, QPOS_PER_ROBOT)[:, :2]

    def heights(self, state) -> jax.Array:
        return state.qpos.reshape(self.n_agents, QPOS_PER_ROBOT)[:, 2]

    def upright(self, state) -> jax.Array:
        """``(n_agents,)``: the z component of each chassis' up axis (1 level, 0 on its side)."""
        q = state.qpos.reshape(self.n_agents, QPOS_PER_ROBOT)
        return 1 - 2 * (q[:, 4] ** 2 + q[:, 5] ** 2)

    def headings(self, state) -> jax.Array:
        """``(cos, sin)`` of each robot's forward (body x) axis projected on the ground."""
        q = state.qpos.reshape(self.n_agents, QPOS_PER_ROBOT)[:, 3:7]
        w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        fwd = jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z)], axis=-1)
        return fwd / jnp.maximum(jnp.linalg.norm(fwd, axis=-1, keepdims=True), 1e-6)

    def goal_distance(self, state) -> jax.Array:
        return jnp.linalg.norm(self.positions(state) - state.goals, axis=-1)

    def inside_keepout(self, state) -> jax.Array:
        if not self.n_obstacles:
            return jnp.zeros((self.n_agents,), bool)
        return ~self._clear_of(self.positions(state), state.obstacles, self.avoid_radius)

    def risky(self, state) -> jax.Array:
        pos = self.positions(state)
        d = jnp.linalg.norm(pos[:, None] - pos[None], axis=-1)
        close = (d < 2 * BODY_RADIUS + self.risky_gap) & ~jnp.eye(self.n_agents, dtype=bool)
        return close.any()

    @staticmethod
    def _nearest_offset(me, others, exclude=None):
        d = others - me
        dist = jnp.sum(d * d, axis=-1)
        if exclude is not None:
            dist = jnp.where(exclude, jnp.inf, dist)
        return d[jnp.argmin(dist)]

    def observe(self, state: FormationState) -> jax.Array:
        pos = self.positions(state)
        heading = self.headings(state)
        eye = jnp.eye(self.n_agents, dtype=bool)

        def one(i):
            me = pos[i]
            obstacle = (
                self._nearest_offset(me, state.obstacles) if self.n_obstacles else jnp.zeros(2)
            )
            other = self._nearest_offset(me, pos, eye[i]) if self.n_agents > 1 else jnp.zeros(2)
            return jnp.concatenate([heading[i], obstacle, state.goals[i] - me, other])

        return jax.vmap(one)(jnp.arange(self.n_agents))

    def global_state(self, state: FormationState) -> jax.Array:
        return jnp.concatenate(
            [
                self.positions(state).reshape(-1),
                self.headings(state).reshape(-1),
                state.goals.reshape(-1),
                state.obstacles.reshape(-1),
                (state.t / self.max_steps).astype(jnp.float32)[None],
            ]
        )


# ----------------------------------------------------------------------------------------------
# Registry
# ----------------------------------------------------------------------------------------------


_F = FormationChange  # its field defaults are the options' defaults


# MJX steps a few hundred control steps per second on a laptop CPU: a smaller default budget than
# the kinematic tasks', and 40 gradient steps per MAPPO update (cheap next to the env steps); no
# layer norm of the metre-scale inputs, which hid how near a goal is (docs/design.md §11). The
# command line still wins.
@run_defaults(
    total_steps=48_000,
    seeds=2,
    alg={"feature_norm": False},
    mappo={"update_epochs": 10, "num_minibatches": 4},
)
def make_formation(
    n_agents: int = _F.n_agents,  # e-puck robots
    n_obstacles: int = _F.n_obstacles,  # obstacles on the arena
    max_steps: int = _F.max_steps,  # episode length limit (control steps of 0.05 s)
    noise: float = _F.noise,  # peak terrain height in centimetres (0: flat)
    terrain_seed: int | None = _F.terrain_seed,  # null: a new terrain per episode; int: one map
    group: str = _F.group_name,  # symmetry group: d4 | c4 | c2 | trivial
) -> FormationChange:
    """``env=formation`` (needs the mjx extra): ``noise`` is the peak terrain height in
    centimetres (0 = flat); ``terrain_seed`` null draws a new terrain every episode (symmetric in
    distribution), an int fixes one map; ``group`` d4 | c4 | c2 | trivial. A
    control step is 0.05 s."""
    return FormationChange(
        n_agents=int(n_agents),
        n_obstacles=int(n_obstacles),
        max_steps=int(max_steps),
        noise=float(noise),
        terrain_seed=None if terrain_seed is None else int(terrain_seed),
        group_name=group,
    )
