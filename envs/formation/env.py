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
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import Box, Environment, run_defaults, stack_params
from pse_jax.errors import ConfigError, MissingExtra
from pse_jax.symmetry import Group, Invariant, Vec2, build_group, planar_group

MJX_EXTRA_HINT = 'the formation env needs MuJoCo MJX: pip install -e ".[mjx]"'

# e-puck geometry (metres, kilograms)
WHEEL_RADIUS = 0.0205
AXLE_HALF = 0.0265
BODY_RADIUS = 0.035
MAX_WHEEL_SPEED = 6.28  # rad/s
CHASSIS_MASS, WHEEL_MASS = 0.13, 0.015
# Motors: velocity servos with gain MOTOR_KV (N m s/rad) and torque limit MOTOR_TORQUE (N m; the
# reaction on the chassis, twice the limit, stays below the restoring moment of the weight about a
# caster, 0.16 kg * 9.81 * 0.025 m = 0.04 N m); a wheel armature WHEEL_ARMATURE (kg m^2, a geared
# motor's rotor) keeps float32 MJX from tipping robots over (docs/design.md §11).
MOTOR_KV, MOTOR_TORQUE = 0.002, 0.01
WHEEL_ARMATURE = 1e-4
WHEEL_DAMPING = 1e-5  # N m s/rad, the hinge's own friction
# Casters: two small frictionless spheres in front of and behind the axle (an e-puck's sliders)
CASTER_RADIUS, CASTER_MASS = 0.004, 0.001
CASTER_X, CASTER_Z = 0.025, -0.0165  # offset from the axle centre (their bottoms touch the ground)
CHASSIS_Z = 0.005  # chassis sphere centre above the axle
TIPPED_UP_Z = (
    0.9  # a robot whose up axis' z falls below this (leaning > 26 degrees) has tipped over
)
# Friction (sliding, torsional, rolling): grippy wheels; a near-frictionless ground for the casters
WHEEL_FRICTION, GROUND_FRICTION = "1 0.005 0.0001", "0.01 0.005 0.0001"
HFIELD_TOP, HFIELD_BASE = 1.0, 0.05  # MJCF hfield size: top height scale and base depth (metres)
# Collision bits (MuJoCo: two geoms touch when contype of one & conaffinity of the other != 0): the
# heightfield touches wheels and casters, an obstacle column wheels and chassis, chassis each other
# and the wall planes
GROUND_BIT, CHASSIS_BIT, COLUMN_BIT = 1, 2, 4
# how far a wheel's outer side reaches past the chassis sphere: the wall planes stand this much (and
# 5 mm of contact softness) inside the foot of the heightfield's wall ring
WHEEL_OVERHANG = AXLE_HALF + WHEEL_RADIUS - BODY_RADIUS

# where the parts of a robot's observation sit (``obs_layout``)
OBS_HEADING, OBS_OBSTACLE, OBS_GOAL, OBS_ROBOT = slice(0, 2), slice(2, 4), slice(4, 6), slice(6, 8)

QPOS_PER_ROBOT = 9  # free joint (3 position + 4 quaternion), left wheel, right wheel
QVEL_PER_ROBOT = 8  # free joint (3 linear world + 3 angular body), left wheel, right wheel


def _import_mjx():
    try:
        import mujoco

        # mujoco.mjx prints "Failed to import warp" when the optional GPU backend is absent
        with contextlib.redirect_stdout(io.StringIO()):
            from mujoco import mjx
    except ImportError as err:  # pragma: no cover - exercised by the no-mujoco test via monkeypatch
        raise MissingExtra(MJX_EXTRA_HINT) from err
    return mujoco, mjx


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
# Terrain
# ----------------------------------------------------------------------------------------------


def _fade(t):
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


def perlin(key, size: int, res: int) -> jax.Array:
    """Perlin gradient noise ``[size, size]`` on a ``res x res`` lattice spanning the grid."""
    angles = jax.random.uniform(key, (res + 1, res + 1), maxval=2 * math.pi)
    grads = jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)  # [gy, gx, 2]
    u = jnp.linspace(0.0, res, size)
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, res - 1)
    f = u - i0
    fy, fx = f[:, None], f[None, :]
    iy, ix = i0[:, None], i0[None, :]

    def corner(dy, dx):
        g = grads[iy + dy, ix + dx]
        return g[..., 0] * (fx - dx) + g[..., 1] * (fy - dy)

    sx, sy = _fade(fx), _fade(fy)
    bottom = corner(0, 0) + sx * (corner(0, 1) - corner(0, 0))
    top = corner(1, 0) + sx * (corner(1, 1) - corner(1, 0))
    return bottom + sy * (top - bottom)


def terrain_heights(key, size: int, noise_cm, base_res: int = 4, octaves: int = 2) -> jax.Array:
    """Heights in metres, in ``[0, noise_cm / 100]``, exactly 0 when ``noise_cm == 0``."""
    keys = jax.random.split(key, octaves)
    p = sum(0.5**k * perlin(keys[k], size, base_res * 2**k) for k in range(octaves))
    lo, hi = p.min(), p.max()
    unit = (p - lo) / jnp.maximum(hi - lo, 1e-6)
    return unit * (noise_cm / 100.0)


# ----------------------------------------------------------------------------------------------
# The environment
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FormationChange(Environment):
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

    @property
    def cell(self) -> float:
        return 2 * self.half_width / (self.grid - 1)

    @property
    def wall(self) -> float:
        """Distance from the centre to each wall plane (metres): a wheel's outer side stays clear of
        the wall ring's slope, which starts two heightfield cells in from the edge."""
        return self.half_width - 2 * self.cell - WHEEL_OVERHANG - 0.005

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

    # ------------------------------------------------------------------ MuJoCo model
    def mjcf(self) -> str:
        """The MJCF of the arena: one heightfield and ``n_agents`` wheeled robots."""
        robots = "".join(self._robot_xml(i) for i in range(self.n_agents))
        # vertical capsules (MJX's sphere-capsule contact is closed-form, its sphere-cylinder one an
        # iterative SDF search) whose straight side spans +-wall_height about the flat ground, so
        # no terrain hides a column's foot and no robot reaches its cap; placeholder positions,
        # set per episode from ``state.obstacles``
        columns = "".join(
            f'<geom name="column{j}" type="capsule" '
            f'size="{self.obstacle_radius} {self.wall_height}" pos="{-0.5 + 0.25 * j} 0.5 0" '
            f'contype="{COLUMN_BIT | CHASSIS_BIT}" conaffinity="0"/>'
            for j in range(self.n_obstacles)
        )
        # the walls: planes facing the centre that only the chassis meets (the chassis reaches a
        # plane first on every heading; frictionless, so robots slide along them), condim 1 by
        # priority over the chassis' 3: one constraint row per contact
        walls = "".join(
            f'<geom name="wall{k}" type="plane" size="0 0 1" '
            f'pos="{self.wall * x} {self.wall * y} 0" zaxis="{-x} {-y} 0" contype="{CHASSIS_BIT}" '
            'conaffinity="0" condim="1" priority="1"/>'
            for k, (x, y) in enumerate(((1, 0), (0, 1), (-1, 0), (0, -1)))
        )
        motors = "".join(
            f'<velocity joint="{side}{i}" kv="{MOTOR_KV}" '
            f'ctrlrange="{-MAX_WHEEL_SPEED} {MAX_WHEEL_SPEED}" '
            f'forcerange="{-MOTOR_TORQUE} {MOTOR_TORQUE}"/>'
            for i in range(self.n_agents)
            for side in ("left", "right")
        )
        custom = (
            ""
            if self.max_contact_points is None
            else '<custom><numeric name="max_contact_points" '
            f'data="{self.max_contact_points}"/></custom>'
        )
        return f"""<mujoco model="formation">
  <option timestep="{self.timestep}" integrator="implicitfast" solver="{self.solver}"
          iterations="{self.solver_iterations}" ls_iterations="{self.ls_iterations}"/>
  {custom}
  <asset><hfield name="terrain" nrow="{self.grid}" ncol="{self.grid}"
                 size="{self.half_width} {self.half_width} {HFIELD_TOP} {HFIELD_BASE}"/></asset>
  <worldbody>
    <geom name="ground" type="hfield" hfield="terrain" contype="{GROUND_BIT}" conaffinity="0"
          condim="1" friction="{GROUND_FRICTION}"/>
    {columns}
    {walls}
    {robots}
  </worldbody>
  <actuator>{motors}</actuator>
</mujoco>"""

    def _robot_xml(self, i: int) -> str:
        x = -0.5 + 1.0 * i / max(self.n_agents, 1)  # placeholder pose; reset overwrites qpos
        wheel = (
            f'type="sphere" size="{WHEEL_RADIUS}" mass="{WHEEL_MASS}" contype="0" '
            f'conaffinity="{GROUND_BIT | COLUMN_BIT}" condim="3" friction="{WHEEL_FRICTION}"'
        )
        caster = (
            f'type="sphere" size="{CASTER_RADIUS}" mass="{CASTER_MASS}" contype="0" '
            f'conaffinity="{GROUND_BIT}" condim="1"'
        )
        return f"""
    <body name="robot{i}" pos="{x} 0 {WHEEL_RADIUS}">
      <freejoint name="root{i}"/>
      <geom name="chassis{i}" type="sphere" size="{BODY_RADIUS}" pos="0 0 {CHASSIS_Z}"
            mass="{CHASSIS_MASS}" contype="{CHASSIS_BIT}" conaffinity="{CHASSIS_BIT}"/>
      <geom name="caster_front{i}" pos="{CASTER_X} 0 {CASTER_Z}" {caster}/>
      <geom name="caster_back{i}" pos="{-CASTER_X} 0 {CASTER_Z}" {caster}/>
      <body name="left_wheel{i}" pos="0 {AXLE_HALF} 0">
        <joint name="left{i}" type="hinge" axis="0 1 0" damping="{WHEEL_DAMPING}"
               armature="{WHEEL_ARMATURE}"/><geom {wheel}/></body>
      <body name="right_wheel{i}" pos="0 {-AXLE_HALF} 0">
        <joint name="right{i}" type="hinge" axis="0 1 0" damping="{WHEEL_DAMPING}"
               armature="{WHEEL_ARMATURE}"/><geom {wheel}/></body>
    </body>"""

    @functools.cached_property
    def mj_model(self):
        mujoco, _ = _import_mjx()
        return mujoco.MjModel.from_xml_string(self.mjcf())

    @functools.cached_property
    def _mjx(self):
        _, mjx = _import_mjx()
        with jax.ensure_compile_time_eval():
            model = mjx.put_model(self.mj_model)
            return model, mjx.make_data(model)

    @property
    def mjx_model(self):
        return self._mjx[0]

    # ------------------------------------------------------------------ heightfield
    def vertex_coords(self) -> np.ndarray:
        """Vertex coordinates along one axis, exactly antisymmetric about 0."""
        n = self.grid
        return self.half_width * (2 * np.arange(n) - (n - 1)) / (n - 1)

    def hfield(self, terrain) -> jax.Array:
        """Heights ``[grid, grid]`` (metres): the terrain inside a 2-vertex wall ring."""
        n = self.grid
        idx = np.arange(n)
        ring = np.minimum(idx, n - 1 - idx) < 2
        return jnp.where(jnp.asarray(ring[:, None] | ring[None, :]), self.wall_height, terrain)

    @functools.cached_property
    def column_geoms(self) -> np.ndarray:
        """The obstacle columns' geom ids in ``mj_model``."""
        return np.asarray(
            [self.mj_model.geom(f"column{j}").id for j in range(self.n_obstacles)], np.int32
        )

    def episode_model(self, model, terrain, obstacles):
        """``model`` (an ``mjx.Model``) with this episode's heightfield and obstacle positions."""
        pos = model.geom_pos.at[self.column_geoms, :2].set(obstacles)
        return model.replace(hfield_data=self.hfield(terrain).reshape(-1), geom_pos=pos)

    def load_episode(self, mj_model, terrain, obstacles) -> None:
        """Write this episode's heightfield and obstacle positions into a C ``mujoco.MjModel``."""
        mj_model.hfield_data[:] = np.asarray(self.hfield(terrain), np.float32).reshape(-1)
        mj_model.geom_pos[self.column_geoms, :2] = np.asarray(obstacles)

    def ground_height(self, terrain, xy) -> jax.Array:
        """Bilinear terrain height (metres) under points ``xy [k, 2]``."""
        n = self.grid
        u = (xy + self.half_width) / self.cell
        i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, n - 2)
        f = u - i0
        cx, cy = i0[:, 0], i0[:, 1]
        fx, fy = f[:, 0], f[:, 1]
        h00, h01 = terrain[cy, cx], terrain[cy, cx + 1]
        h10, h11 = terrain[cy + 1, cx], terrain[cy + 1, cx + 1]
        return (1 - fy) * ((1 - fx) * h00 + fx * h01) + fy * ((1 - fx) * h10 + fx * h11)

    def draw_terrain(self, key, params: FormationParams):
        fixed = jax.random.PRNGKey(jnp.maximum(params.terrain_seed, 0))
        k = jax.tree_util.tree_map(
            lambda a, b: jnp.where(params.terrain_seed >= 0, a, b), fixed, key
        )
        return terrain_heights(k, self.grid, params.noise)

    # ------------------------------------------------------------------ layouts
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

    # ------------------------------------------------------------------ layouts and group
    def obs_layout(self):
        return [Vec2("heading"), Vec2("nearest_obstacle"), Vec2("goal"), Vec2("nearest_robot")]

    def state_layout(self):
        n = self.n_agents
        return (
            [Vec2(f"position{i}") for i in range(n)]
            + [Vec2(f"heading{i}") for i in range(n)]
            + [Vec2(f"goal{i}") for i in range(n)]
            + [Vec2(f"obstacle{j}") for j in range(self.n_obstacles)]
            + [Invariant("time", 1)]
        )

    @functools.cache  # noqa: B019 (envs are frozen, hashable dataclasses kept for the process)
    def group(self, name: str | None = None) -> Group:
        """Rotations and reflections of the plane; wheel speeds swap under reflections."""
        return build_group(
            name or self.group_name,
            self.obs_layout(),
            self.state_layout(),
            wheel_action_matrix,
            self.obs_dim,
            self.state_dim,
            discrete=False,
        )

    def transform_state(self, state: FormationState, group: Group, g):
        rot = group.vec[g]
        qpos = state.qpos.reshape(self.n_agents, QPOS_PER_ROBOT)
        qvel = state.qvel.reshape(self.n_agents, QVEL_PER_ROBOT)
        warm = state.qacc_warmstart.reshape(self.n_agents, QVEL_PER_ROBOT)
        return state.replace(
            qpos=jax.vmap(lambda q: transform_robot_qpos(q, rot))(qpos).reshape(-1),
            qvel=jax.vmap(lambda v: transform_robot_qvel(v, rot))(qvel).reshape(-1),
            qacc_warmstart=jax.vmap(lambda v: transform_robot_qvel(v, rot))(warm).reshape(-1),
            goals=state.goals @ rot.T,
            obstacles=state.obstacles @ rot.T,
        )


# ----------------------------------------------------------------------------------------------
# Group action on wheel speeds and on one robot's joints
# ----------------------------------------------------------------------------------------------


def wheel_action_matrix(rot: np.ndarray) -> np.ndarray:
    """Identity for rotations; left and right wheel swap under reflections."""
    return np.eye(2) if np.linalg.det(rot) > 0 else np.array([[0.0, 1.0], [1.0, 0.0]])


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _split_rotation(rot):
    """``rot = Rz(phi) @ diag(1, det)``: the determinant and ``phi``."""
    det = rot[0, 0] * rot[1, 1] - rot[0, 1] * rot[1, 0]
    phi = jnp.arctan2(rot[1, 0], rot[0, 0])  # first column of rot = first column of Rz(phi)
    return det, phi


def transform_robot_qpos(q, rot):
    """One robot's ``[x, y, z, quat(4), left, right]`` moved by the 2x2 group matrix ``rot``.

    A reflection mirrors the robot too (its body y axis flips), so the new orientation is
    ``G R D`` with ``G = diag(rot, 1)`` and ``D = diag(1, det, 1)``: for the quaternion, the
    reflection across the xz plane maps ``(w, x, y, z)`` to ``(w, -x, y, -z)``, then ``Rz(phi)``
    is applied; the wheels swap."""
    det, phi = _split_rotation(rot)
    xy = rot @ q[:2]
    quat = q[3:7]
    mirrored = jnp.stack([quat[0], -quat[1], quat[2], -quat[3]])
    quat = jnp.where(det < 0, mirrored, quat)
    quat = _quat_mul(jnp.stack([jnp.cos(phi / 2), 0.0, 0.0, jnp.sin(phi / 2)]), quat)
    wheels = jnp.where(det < 0, q[7:9][::-1], q[7:9])
    return jnp.concatenate([xy, q[2:3], quat, wheels])


def transform_robot_qvel(v, rot):
    """One robot's ``[v_world(3), omega_body(3), left, right]``: linear velocity rotates with
    ``rot``; the body-frame angular velocity is unchanged by rotations and becomes
    ``(-wx, wy, -wz)`` under reflections; wheel rates swap under reflections."""
    det, _ = _split_rotation(rot)
    lin = jnp.concatenate([rot @ v[:2], v[2:3]])
    ang = v[3:6] * jnp.stack([det, 1.0, det])
    wheels = jnp.where(det < 0, v[6:8][::-1], v[6:8])
    return jnp.concatenate([lin, ang, wheels])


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
    n_agents: int = _F.n_agents,
    n_obstacles: int = _F.n_obstacles,
    max_steps: int = _F.max_steps,
    noise: float = _F.noise,
    terrain_seed: int | None = _F.terrain_seed,
    group: str = _F.group_name,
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
