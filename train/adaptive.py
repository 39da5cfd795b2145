"""Adaptive PSE inside the compiled update: measure each group element's symmetry breaking and
turn it into that element's trust, for MAPPO, QMIX and MADDPG alike.

The breaking is measured with ``pse_jax.breaking.measure_states`` (per element, no permutation test)
every ``pse.remeasure_every`` updates on the states and actions of the learner's own rollout,
starting with the first update, before its loss: a learner starts from ``initial`` (nothing is
measured at initialisation, since the first update's measurement would replace it unused).
``pse_jax.pse.adaptive_trust`` turns it into a trust in ``(0, 1]`` per element; the identity is
trusted fully. ``PSEConfig.element_weights`` turns trust into the consistency weight and the
augmented-sample share of every element.

``pse.trust=local`` (MAPPO) keeps each measured state's numbers too (``Local``) and gives every
sample a loss reads its own trust per element (``local_trust``): the measured states' reward gaps
and MMD^2 averaged with Nadaraya-Watson weights, a Gaussian kernel on the critic's input, and their
standard error from the weights' effective number of states, through the same rule
(docs/design.md §19). An element is then used where it holds and not where it breaks.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import Environment
from pse_jax import breaking
from pse_jax import pse as P
from pse_jax.symmetry import Group

NEXT_STATES = 16  # next states per side of each measured (s, a, g)


@struct.dataclass
class Local:
    """``pse.trust=local``: the last measurement, state by state. ``features [n, D]``: the critic's
    input (the global state) at each measured state; ``eps, mmd2 [G, n]``: each state's
    breaking per element (``breaking.PerState``); ``reward_std [G]``: the reward scale;
    ``bandwidth``: the kernel's, the median distance between the measured states' features."""

    features: jax.Array
    eps: jax.Array
    mmd2: jax.Array
    reward_std: jax.Array
    bandwidth: jax.Array


def initial_local(group: Group, samples: int, feature_dim: int) -> Local:
    """Before any measurement: no breaking anywhere (full trust, as ``initial``)."""
    G = group.size
    return Local(
        features=jnp.zeros((samples, feature_dim)),
        eps=jnp.zeros((G, samples)),
        mmd2=jnp.zeros((G, samples)),
        reward_std=jnp.ones((G,)),
        bandwidth=jnp.ones(()),
    )


def local_trust(local: Local, features: jax.Array, gamma: float, scale: float) -> jax.Array:
    """Trust ``[..., G]`` of every sample with critic input ``features [..., D]``: the measured
    states' per-element ``eps`` and ``mmd2`` averaged with weights ``w = softmax(-|z - z_j|^2 /
    (2 h^2))`` over the measured states ``j``, each average's standard error the states' spread
    times ``sqrt(sum_j w_j^2)``, through ``pse.adaptive_trust``. With a flat kernel
    (``h -> inf``) this is the global trust of the same measurement; a sample far from every
    measured state takes its nearest ones' (the softmax never divides by 0). The identity is
    trusted fully."""
    lead = features.shape[:-1]
    z = features.reshape(-1, features.shape[-1])
    d2 = breaking.sq_dists(z, local.features)  # [M, n]
    w = jax.nn.softmax(-d2 / (2.0 * jnp.square(local.bandwidth)), axis=-1)
    spread = jnp.sqrt(jnp.sum(jnp.square(w), axis=-1))[:, None]  # [M, 1]: 1/sqrt(effective n)
    eps, mmd2 = w @ local.eps.T, w @ local.mmd2.T  # [M, G]
    trust = P.adaptive_trust(
        eps,
        local.eps.std(axis=-1) * spread,
        mmd2,
        local.mmd2.std(axis=-1) * spread,
        local.reward_std,
        gamma,
        scale,
    )
    return trust.at[:, 0].set(1.0).reshape(lead + (trust.shape[-1],))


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
    features=None,
):
    """``(trust [G], breaking [G, 4], local)`` of the measured ``states`` and ``actions``,
    ``breaking`` holding ``(eps, delta, mmd2, mmd2_se)`` of each element; ``local`` (``Local``)
    when the states' critic ``features [n, D]`` are given (``pse.trust=local``), else ``None``."""
    b, per_state = breaking.measure_states(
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
    local = None
    if features is not None:
        local = Local(
            features=features,
            eps=per_state.eps,
            mmd2=per_state.mmd2,
            reward_std=b.reward_std,
            bandwidth=breaking.median_bandwidth(features),
        )
    summary = jnp.stack([b.eps_mean, b.delta, b.mmd2, b.mmd2_se], axis=-1)
    return trust.at[0].set(1.0), summary, local


def remeasure(
    env,
    group,
    pcfg,
    gamma,
    key,
    env_params,
    update,
    trust,
    breaking,
    env_states,
    actions,
    local=None,
    features=None,
):
    """Re-measure on ``measure_samples`` of a rollout's states ``[T, E, ...]`` and actions when
    ``update`` is a multiple of ``remeasure_every``; else keep ``(trust, breaking, local)``.
    ``features [T, E, D]``: the critic's input of the rollout's states, for ``pse.trust=local``
    (``local`` is then the last ``Local``). Under a vmap over seeds the ``cond`` becomes a select:
    the measurement then runs every update."""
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
            None if features is None else flat(features),
        ),
        lambda: (trust, breaking, local),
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
