"""The formation env's symmetry: how a rotation or reflection of the plane acts on wheel speeds
(they swap under reflections) and on one robot's joint positions and velocities, and the env's
observation and state layouts, group and ``transform_state``."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from envs.formation.model import QPOS_PER_ROBOT, QVEL_PER_ROBOT
from pse_jax.symmetry import Group, Invariant, Vec2, build_group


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


class FormationSymmetry:
    """Layouts, group and ``transform_state`` of a ``FormationChange`` (a mixin without fields:
    it reads the env's ``n_agents``, ``n_obstacles``, ``group_name`` and dimensions)."""

    def obs_layout(self):
        # in the order of ``FormationChange.observe`` (``env.OBS_HEADING`` ... ``env.OBS_ROBOT``)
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

    def transform_state(self, state, group: Group, g):
        """``state`` (a ``FormationState``) moved by group element ``g``: robots' poses, velocities
        and warm start, goals and obstacles; the terrain stays (it breaks the symmetry)."""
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
