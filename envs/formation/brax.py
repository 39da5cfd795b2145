"""An interactive 3-D page of one formation-change episode, drawn by brax's HTML viewer.

``brax.io.mjcf.load_model`` turns the env's MuJoCo model into a brax ``System`` and
``brax.io.json`` / ``brax.io.html`` write the page: a three.js scene you can orbit, zoom and
scrub through in time. Two things are filled in here. The robots' body poses per step come from C
MuJoCo's forward kinematics on the episode's ``qpos`` (the MJX rollout keeps joint positions, not
body frames). brax's viewer draws no heightfields, so the episode's heightfield (terrain and
walls) goes into the page as a triangle mesh of its vertex grid, the obstacle columns as
capsules at the episode's positions, and each robot's goal as a small sphere in its colour. The
page loads three.js and brax's viewer script from public CDNs when it is opened (it needs a
browser with network access).
"""

from __future__ import annotations

import contextlib
import io
import json
import types
import warnings

import numpy as np

from envs.formation.env import FormationChange
from envs.formation.model import BODY_RADIUS

GOAL_RGBA = [
    (0.12, 0.47, 0.71),
    (1.0, 0.5, 0.05),
    (0.17, 0.63, 0.17),
    (0.84, 0.15, 0.16),
    (0.58, 0.4, 0.74),
    (0.55, 0.34, 0.29),
    (0.89, 0.47, 0.76),
    (0.5, 0.5, 0.5),
]


def _import_brax():
    # mujoco.mjx.warp prints "Failed to import warp" on stdout when brax imports it without warp;
    # brax warns that its own pipelines are unmaintained (only its viewer is used here).
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from brax import base
        from brax.io import html, mjcf
        from brax.io import json as brax_json
    return base, html, mjcf, brax_json


def body_poses(mj_model, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every non-world body's position ``[T, nbody - 1, 3]`` and quaternion ``[T, nbody - 1, 4]``
    (w, x, y, z) at each of the ``T`` rows of ``qpos [T, nq]``, by ``mujoco.mj_kinematics``."""
    import mujoco

    data = mujoco.MjData(mj_model)
    pos, quat = [], []
    for q in np.asarray(qpos, np.float64):
        data.qpos[:] = q
        mujoco.mj_kinematics(mj_model, data)
        pos.append(data.xpos[1:].copy())
        quat.append(data.xquat[1:].copy())
    return np.stack(pos), np.stack(quat)


def terrain_mesh(env: FormationChange, hfield: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The heightfield ``[grid, grid]`` (metres, row = y) as vertices ``[grid**2, 3]`` and
    counter-clockwise triangles ``[2 (grid - 1)**2, 3]`` (two per grid cell, normals up)."""
    n = env.grid
    c = env.vertex_coords()
    x, y = np.meshgrid(c, c)  # [row = y, col = x], as MuJoCo lays out hfield_data
    vert = np.stack([x.ravel(), y.ravel(), np.asarray(hfield, np.float64).ravel()], axis=-1)
    i = np.arange(n - 1)
    corner = (i[:, None] * n + i[None, :]).ravel()  # lower-left vertex of each cell
    right, up, diag = corner + 1, corner + n, corner + n + 1
    face = np.concatenate([np.stack([corner, right, diag], -1), np.stack([corner, diag, up], -1)])
    return vert, face


def page(env: FormationChange, ep, height: int | str = "100vh") -> str:
    """The HTML text of brax's viewer playing ``ep`` (an
    ``envs.formation.render.FormationEpisode``)."""
    base, html, mjcf, brax_json = _import_brax()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        system = mjcf.load_model(env.mj_model)
    pos, quat = body_poses(env.mj_model, ep.qpos)
    states = [types.SimpleNamespace(x=base.Transform(pos=p, rot=q)) for p, q in zip(pos, quat)]
    scene = json.loads(brax_json.dumps(system, states))
    vert, face = terrain_mesh(env, ep.hfield)
    # the model's heightfield and its columns at their placeholder positions make way for the
    # episode's; the wall planes are infinite, and the mesh's wall ring draws the walls
    world = [
        g
        for g in scene["geoms"].get("world", [])
        if g["name"] not in ("HeightMap", "Capsule", "Plane")
    ]
    world.append(
        {
            "name": "Mesh",
            "link_idx": -1,
            "pos": [0.0, 0.0, 0.0],
            "rot": [1.0, 0.0, 0.0, 0.0],
            "rgba": [0.45, 0.43, 0.4, 1.0],
            "size": [1.0, 1.0, 1.0],
            "vert": vert.round(5).tolist(),
            "face": face.tolist(),
        }
    )
    for o in np.asarray(ep.obstacles):
        world.append(
            {
                "name": "Capsule",
                "link_idx": -1,
                "pos": [float(o[0]), float(o[1]), 0.0],
                "rot": [1.0, 0.0, 0.0, 0.0],
                "rgba": [0.15, 0.15, 0.15, 1.0],
                "size": [env.obstacle_radius, env.wall_height, 0.0],
            }
        )
    for i, goal in enumerate(np.asarray(ep.goals)):
        world.append(
            {
                "name": "Sphere",
                "link_idx": -1,
                "pos": [float(goal[0]), float(goal[1]), 0.0],
                "rot": [1.0, 0.0, 0.0, 0.0],
                "rgba": [*GOAL_RGBA[i % len(GOAL_RGBA)], 0.6],
                "size": [0.5 * BODY_RADIUS, 0.0, 0.0],
            }
        )
    scene["geoms"]["world"] = world
    for i in range(env.n_agents):  # each robot's chassis and casters in its goal's colour
        for g in scene["geoms"].get(f"robot{i}", []):
            g["rgba"] = [*GOAL_RGBA[i % len(GOAL_RGBA)], 1.0]
    return html.render_from_json(json.dumps(scene), height=height, colab=False, base_url=None)


def save_page(env: FormationChange, ep, path) -> None:
    """Write ``page(env, ep)`` to ``path`` (an ``.html`` file)."""
    with open(path, "w") as f:
        f.write(page(env, ep))
