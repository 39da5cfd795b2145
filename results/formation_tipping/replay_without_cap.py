"""Replay one greedy episode (reset key 100 + episode) of a trained formation run with its own env
and with the same env without a contact cap; print every robot's up-z and position around step t0:

    python results/formation_tipping/replay_without_cap.py <run dir> <seed> <episode> <t0>"""

import dataclasses
import sys

sys.path.insert(0, ".")
from pathlib import Path

import jax
import numpy as np

from envs.core import AutoReset
from envs.rollout import reset_envs
from envs.rollout import rollout as rollout_envs
from pse_jax.trained import load_trained

run = load_trained(Path(sys.argv[1]))
seed, epi, t0 = map(int, sys.argv[2:5])
base = run.exp.env
carry, act = run.learner.greedy(run.seed_state(seed))


def one_env(c, k, obs, starts):
    c, a = act(c, obs[0])
    return c, a[None], None


for name, env in [("cap16", base), ("capNone", dataclasses.replace(base, max_contact_points=None))]:
    wrapped = AutoReset(env)
    k_reset, k_roll = jax.random.split(jax.random.PRNGKey(100 + epi))
    envs = reset_envs(wrapped, k_reset, run.exp.env_params, 1)
    f = jax.jit(
        lambda envs, c, k: rollout_envs(
            wrapped, run.exp.env_params, one_env, envs, c, k, t0 + 5, keep_states=True
        )
    )
    *_, trace = f(envs, carry, k_roll)
    st = jax.tree_util.tree_map(lambda x: x[:, 0], trace.env_state)
    q = np.asarray(st.qpos).reshape(t0 + 5, env.n_agents, -1)
    up = 1 - 2 * (q[..., 4] ** 2 + q[..., 5] ** 2)
    print(
        name,
        "tipped at end:",
        (up[-1] < 0.9).nonzero()[0].tolist(),
        "min up over episode",
        up.min(0).round(3),
    )
    for t in range(t0 - 4, t0 + 5):
        print(" ", t, up[t].round(3), q[t, :, :2].round(3).tolist())
