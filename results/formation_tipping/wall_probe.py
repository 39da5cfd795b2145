"""Four robots 0.8 m from the centre drive at full speed into the four walls, at a slant off the
wall's normal, for 240 control steps on flat ground; prints each robot's lowest up-axis z (1:
level, below 0.9: tipped) and highest axle. Run from a checkout's root:

    PYTHONPATH=. python results/formation_tipping/wall_probe.py [default|none|<cap>]

``none`` / ``<cap>`` set ``max_contact_points`` (the env default otherwise)."""

import math
import sys

import jax
import jax.numpy as jnp
import numpy as np

from envs.formation import FormationChange, FormationState, make_params

arg = sys.argv[1] if len(sys.argv) > 1 else "default"
env = (
    FormationChange()
    if arg == "default"
    else FormationChange(max_contact_points=None if arg == "none" else int(arg))
)
step = jax.jit(env.step)
flat = jnp.zeros((env.grid, env.grid))
xy = jnp.asarray([[0.8, 0.0], [0.0, 0.8], [-0.8, 0.0], [0.0, -0.8]], jnp.float32)
print(f"max_contact_points={env.max_contact_points}")
for slant_deg in (0, 20, 45, 70):
    a = math.radians(slant_deg)
    heading = jnp.asarray([a, math.pi / 2 + a, math.pi + a, -math.pi / 2 + a], jnp.float32)
    nv = env.mj_model.nv
    s = FormationState(
        qpos=env.initial_qpos(xy, heading, flat),
        qvel=jnp.zeros(nv),
        qacc_warmstart=jnp.zeros(nv),
        terrain=flat,
        goals=xy,
        obstacles=jnp.asarray([[0.3, 0.3], [-0.3, -0.3]], jnp.float32),
        t=jnp.asarray(0, jnp.int32),
    )
    low, high = np.ones(4), np.zeros(4)
    for k in range(240):
        _, s, *_ = step(jax.random.PRNGKey(k), s, jnp.ones((4, 2)), make_params(0.0))
        low = np.minimum(low, np.asarray(env.upright(s)))
        high = np.maximum(high, np.asarray(env.heights(s)))
    print(
        f"slant {slant_deg:2d} deg: lowest up-z {low.round(3).tolist()}  highest axle (m) "
        f"{high.round(3).tolist()}"
    )
