"""Formation change (supplement §3, §4.3): e-puck robots on a Perlin-noise heightfield in MuJoCo
MJX, as a package whose modules each have one job (``env.py``'s doc describes the task):

* ``model``: the e-puck constants, the MJCF text, the MuJoCo and MJX models (``FormationModel``);
* ``terrain``: Perlin noise and the heightfield (``FormationTerrain``);
* ``symmetry``: the group action on wheel speeds and on a robot's joints, the layouts, ``group``
  and ``transform_state`` (``FormationSymmetry``);
* ``env``: ``FormationParams``, ``FormationState``, ``make_params``, the ``FormationChange`` env
  (the three mixins above and ``envs.core.Environment``) and ``make_formation``;
* ``render``: top-down GIFs and still strips of episodes (matplotlib; not imported here);
* ``brax``: an episode as brax's interactive 3-D HTML page (brax; not imported here).

Every name other code uses is re-exported here (``from envs.formation import X``). Importing the
package does not import mujoco (the optional ``mjx`` extra): that happens when an env is made.
"""

from envs.formation.env import (
    OBS_GOAL,
    OBS_HEADING,
    OBS_OBSTACLE,
    OBS_ROBOT,
    FormationChange,
    FormationParams,
    FormationState,
    make_formation,
    make_params,
)
from envs.formation.model import (
    AXLE_HALF,
    BODY_RADIUS,
    CASTER_MASS,
    CASTER_RADIUS,
    CASTER_X,
    CASTER_Z,
    CHASSIS_BIT,
    CHASSIS_MASS,
    CHASSIS_Z,
    COLUMN_BIT,
    GROUND_BIT,
    GROUND_FRICTION,
    HFIELD_BASE,
    HFIELD_TOP,
    MAX_WHEEL_SPEED,
    MJX_EXTRA_HINT,
    MOTOR_KV,
    MOTOR_TORQUE,
    QPOS_PER_ROBOT,
    QVEL_PER_ROBOT,
    TIPPED_UP_Z,
    WHEEL_ARMATURE,
    WHEEL_DAMPING,
    WHEEL_FRICTION,
    WHEEL_MASS,
    WHEEL_OVERHANG,
    WHEEL_RADIUS,
    FormationModel,
)
from envs.formation.symmetry import (
    FormationSymmetry,
    transform_robot_qpos,
    transform_robot_qvel,
    wheel_action_matrix,
)
from envs.formation.terrain import (
    FormationTerrain,
    perlin,
    terrain_heights,
)

__all__ = [
    "AXLE_HALF",
    "BODY_RADIUS",
    "CASTER_MASS",
    "CASTER_RADIUS",
    "CASTER_X",
    "CASTER_Z",
    "CHASSIS_BIT",
    "CHASSIS_MASS",
    "CHASSIS_Z",
    "COLUMN_BIT",
    "FormationChange",
    "FormationModel",
    "FormationParams",
    "FormationState",
    "FormationSymmetry",
    "FormationTerrain",
    "GROUND_BIT",
    "GROUND_FRICTION",
    "HFIELD_BASE",
    "HFIELD_TOP",
    "MAX_WHEEL_SPEED",
    "MJX_EXTRA_HINT",
    "MOTOR_KV",
    "MOTOR_TORQUE",
    "OBS_GOAL",
    "OBS_HEADING",
    "OBS_OBSTACLE",
    "OBS_ROBOT",
    "QPOS_PER_ROBOT",
    "QVEL_PER_ROBOT",
    "TIPPED_UP_Z",
    "WHEEL_ARMATURE",
    "WHEEL_DAMPING",
    "WHEEL_FRICTION",
    "WHEEL_MASS",
    "WHEEL_OVERHANG",
    "WHEEL_RADIUS",
    "make_formation",
    "make_params",
    "perlin",
    "terrain_heights",
    "transform_robot_qpos",
    "transform_robot_qvel",
    "wheel_action_matrix",
]
