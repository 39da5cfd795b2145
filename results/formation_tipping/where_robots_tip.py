"""Where do a trained formation run's greedy robots tip over? Episodes 100, 101, ... per seed (the
reset key), the first step each robot's up-z falls below 0.9. From a checkout's root:

    python results/formation_tipping/where_robots_tip.py <run dir> [episodes per seed]"""

import sys

sys.path.insert(0, ".")
from pathlib import Path

import numpy as np

from pse_jax.render import _policy_episode
from pse_jax.trained import load_trained

run = load_trained(Path(sys.argv[1]))
env = run.exp.env
eps = int(sys.argv[2]) if len(sys.argv) > 2 else 2
for seed in range(run.seeds):
    for e in range(eps):
        ep, line = _policy_episode(run, seed, 100 + e)
        q = ep.qpos.reshape(ep.qpos.shape[0], env.n_agents, -1)
        up = 1 - 2 * (q[..., 4] ** 2 + q[..., 5] ** 2)
        for i in range(env.n_agents):
            bad = np.nonzero(up[:, i] < 0.9)[0]
            if len(bad):
                t = bad[0]
                p = q[t, i, :2]
                others = np.delete(q[t, :, :2], i, axis=0)
                near_robot = np.linalg.norm(others - p, axis=1).min()
                near_col = np.linalg.norm(ep.obstacles - p, axis=1).min()
                print(
                    f"seed {seed} ep {e} robot {i} tips at step {t} pos {p.round(3)} |max coord| "
                    f"{np.abs(p).max():.3f} nearest robot {near_robot:.3f} nearest column "
                    f"{near_col:.3f} end up-z {up[-1, i]:.2f}",
                    flush=True,
                )
