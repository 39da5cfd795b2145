"""The MuJoCo side of the formation env: the e-puck's dimensions, masses, motors and contact
settings, the MJCF text of the arena (heightfield, obstacle columns, wall planes, robots), the C
``mujoco.MjModel`` and the MJX model built from it, and the per-episode model (this episode's
heightfield and column positions).

mujoco is imported only by ``_import_mjx``, when a model is built or the env is made (it is the
optional ``mjx`` extra).
"""

from __future__ import annotations

import contextlib
import functools
import io

import jax
import numpy as np

from pse_jax.errors import MissingExtra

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


class FormationModel:
    """The MJCF, MuJoCo and MJX models of a ``FormationChange`` (a mixin without fields: it reads
    the env's ``n_agents``, ``n_obstacles``, geometry and solver settings)."""

    @property
    def wall(self) -> float:
        """Distance from the centre to each wall plane (metres): a wheel's outer side stays clear of
        the wall ring's slope, which starts two heightfield cells in from the edge."""
        return self.half_width - 2 * self.cell - WHEEL_OVERHANG - 0.005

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
