"""The adaptive trust of every group element on wildlife, full against egocentric observation,
C4 and D4, drift 0, 6 and 8: ``train.adaptive.measure`` (the learner's own measurement, default
``pse.measure_samples``) on random-policy states (``envs.rollout.sample_states``).

    python results/quantify/egocentric_trust.py > results/quantify/egocentric_trust.txt

Run from a checkout before ``env.breaking_state`` existed (with that checkout first on
``PYTHONPATH``) it gives the leaking numbers this folder's README quotes.
"""

import jax

from envs import core
from envs.rollout import sample_states
from pse_jax.pse import PSEConfig
from train import adaptive

pcfg = PSEConfig(mode="pse")
for obs in ("full", "egocentric"):
    for group_name in ("c4", "d4"):
        for noise in (0, 6, 8):
            env = core.make("wildlife", obs=obs, group=group_name, noise=noise)
            params, group = env.default_params(), env.group()
            states = sample_states(env, params, jax.random.PRNGKey(1), pcfg.measure_samples)
            actions = env.action_space.sample(
                jax.random.PRNGKey(2), (pcfg.measure_samples, env.n_agents)
            )
            trust, _ = jax.jit(
                lambda k, s, a, env=env, group=group, params=params: adaptive.measure(
                    env, group, pcfg, 0.99, k, params, s, a
                )
            )(jax.random.PRNGKey(3), states, actions)
            cells = " ".join(f"{n}:{float(t):.3f}" for n, t in zip(group.names, trust))
            print(f"obs={obs} group={group_name} drift={noise} {cells}", flush=True)
