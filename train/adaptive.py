"""Adaptive PSE inside the compiled update: measure each group element's symmetry breaking and
turn it into that element's trust, for MAPPO, QMIX and MADDPG alike.

The breaking is measured with ``pse_jax.breaking.measure`` (per element, no permutation test)
every ``pse.remeasure_every`` updates on the states and actions of the learner's own rollout,
starting with the first update, before its loss: a learner starts from ``initial`` (nothing is
measured at initialisation, since the first update's measurement would replace it unused).
``pse_jax.pse.adaptive_trust`` turns it into a trust in ``(0, 1]`` per element; the identity is
trusted fully. ``PSEConfig.element_weights`` turns trust into the consistency weight and the
augmented-sample share of every element.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.core import Environment
from pse_jax import breaking
from pse_jax import pse as P
from pse_jax.symmetry import Group

NEXT_STATES = 16  # next states per side of each measured (s, a, g)


def initial(group: Group) -> tuple[jax.Array, jax.Array]:
    """``(trust [G], breaking [G, 4])`` of a learner's initial state, before any measurement: full
    trust, no breaking."""
    return jnp.ones((group.size,)), jnp.zeros((group.size, 4))


def measure(
    env: Environment,
    group: Group,
    pcfg: P.PSEConfig,
    gamma: float,
    key,
    env_params,
    states,
    actions,
):
    """``(trust [G], breaking [G, 4])`` of the measured ``states`` and ``actions``, ``breaking``
    holding ``(eps, delta, mmd2, mmd2_se)`` of each element."""
    b = breaking.measure(
        env,
        env_params,
        key,
        group,
        states=states,
        actions=actions,
        samples=NEXT_STATES,
        num_permutations=0,
        gamma=gamma,
    )
    trust = P.adaptive_trust(
        b.eps_mean, b.eps_se, b.mmd2, b.mmd2_se, b.reward_std, gamma, pcfg.adaptive_scale
    )
    return trust.at[0].set(1.0), jnp.stack([b.eps_mean, b.delta, b.mmd2, b.mmd2_se], axis=-1)


def remeasure(
    env, group, pcfg, gamma, key, env_params, update, trust, breaking, env_states, actions
):
    """Re-measure on ``measure_samples`` of a rollout's states ``[T, E, ...]`` and actions when
    ``update`` is a multiple of ``remeasure_every``; else keep ``(trust, breaking)``. Under a vmap
    over seeds the ``cond`` becomes a select: the measurement then runs every update."""
    k_measure, k_pick = jax.random.split(key)
    T, E = actions.shape[:2]
    pick = jax.random.choice(k_pick, T * E, (pcfg.measure_samples,), replace=False)
    flat = lambda x: x.reshape((T * E,) + x.shape[2:])[pick]  # noqa: E731
    return jax.lax.cond(
        (update % pcfg.remeasure_every) == 0,
        lambda: measure(
            env,
            group,
            pcfg,
            gamma,
            k_measure,
            env_params,
            jax.tree_util.tree_map(flat, env_states),
            flat(actions),
        ),
        lambda: (trust, breaking),
    )


def metrics(group: Group, pcfg: P.PSEConfig, trust, breaking, weight) -> dict:
    """Scalar metrics: means over the non-identity elements and, when adaptive, one column per
    element (``trust_<name>``, ``delta_<name>``, ``weight_<name>``)."""
    rest = slice(1, None) if group.size > 1 else slice(None)
    out = {
        "consistency_weight": weight[rest].mean(),
        "symmetry_trust": trust[rest].mean(),
        "measured_eps": breaking[rest, 0].mean(),
        "measured_delta": breaking[rest, 1].mean(),
    }
    if pcfg.adaptive:
        for j, name in enumerate(group.names[1:], start=1):
            out[f"trust_{name}"] = trust[j]
            out[f"delta_{name}"] = breaking[j, 1]
            out[f"weight_{name}"] = weight[j]
    return out
