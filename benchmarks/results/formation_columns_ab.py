# control steps/s of env.step (MJX, 64 envs, scan of 50 steps) and of C MuJoCo (one
# model), this checkout's env
import time

import jax
import mujoco
import numpy as np

from envs import core
from envs.formation import make_params

env = core.make("formation")
params = make_params(2.0, terrain_seed=0)
N, T = 64, 50
_, s = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(
    jax.random.split(jax.random.PRNGKey(0), N), params
)


def roll(s, key):
    def body(s, k):
        a = jax.random.uniform(k, (N, env.n_agents, 2), minval=-1, maxval=1)
        _, s, *_ = jax.vmap(env.step, in_axes=(None, 0, 0, None))(k, s, a, params)
        return s, None

    return jax.lax.scan(body, s, jax.random.split(key, T))[0]


f = jax.jit(roll)
s = jax.block_until_ready(f(s, jax.random.PRNGKey(1)))
ts = []
for r in range(3):
    t0 = time.perf_counter()
    s = jax.block_until_ready(f(s, jax.random.PRNGKey(2 + r)))
    ts.append(time.perf_counter() - t0)
m = env.mj_model
s0 = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), s)
if hasattr(env, "load_episode"):  # capsule columns (6236c04 on)
    env.load_episode(m, s0.terrain, s0.obstacles)
else:  # heightfield columns (29c7c85)
    m.hfield_data[:] = np.asarray(env.hfield(s0.terrain, s0.obstacles)).reshape(-1)
d = mujoco.MjData(m)
d.qpos[:] = s0.qpos
rng = np.random.default_rng(0)
t0 = time.perf_counter()
for _k in range(1000):
    d.ctrl[:] = rng.uniform(-6.28, 6.28, m.nu)
    for _ in range(5):
        mujoco.mj_step(m, d)
c = 1000 / (time.perf_counter() - t0)
print(
    f"mjx env.step 64 envs: {N * T / np.median(ts):.0f} control steps/s; C: {c:.0f}; ngeom "
    f"{m.ngeom}"
)
