"""How broken is the symmetry? ``eps_hat``, ``delta_hat`` (MMD) and the Proposition-1 bound.

For sampled pairs ``(s, a)`` — states from rollouts (not only resets) and actions — and **every**
group element ``g`` (a triple ``(s, a, g)``), the simulator is asked directly, through
``transform_state``. Elements do not break alike, so every number below is per element:

* ``eps``: the reward gap ``|R(s, a) - R(gs, ga)|``, each side the mean team reward of ``K`` steps.
  With noisy rewards the gap of two estimates is positive even when ``R`` is invariant, so the
  same gap between two independent estimates of ``R(s, a)`` (the noise floor) is subtracted from
  the mean; an exactly invariant deterministic reward gives zero up to float32 rounding;
* ``delta``: the MMD between ``K`` next global states of ``(s, a)`` and ``K`` next global states of
  ``(gs, ga)`` mapped back by ``g^-1`` (independent keys), RBF kernel with a median-heuristic
  bandwidth. The unbiased MMD^2 estimate of each triple is averaged over triples (``mmd2``, with
  its standard error: centred on zero when the symmetry holds in distribution); ``delta`` is the
  root of that mean, floored at zero, and ``delta_se`` the one-sigma half-width on the same root
  scale (``sqrt(mmd2 + se) - delta``). Averaging the roots instead would be biased upwards by the
  estimator's noise. A permutation test of "the mean MMD^2 is zero" gives a p-value;
* the Proposition-1 bound ``(eps + gamma * delta) / (1 - gamma)``.

Caveat on the bound: Proposition 1 takes the MMD over a class of functions that contains
``max_a' Q(., a')``; the RBF-kernel MMD is over the unit ball of the kernel's RKHS, so the value
here is a *measure* of breaking on a comparable scale, not a certified bound. The exact check on a
tabular instance is in ``pse_jax.tabular``.

Everything is jitted and vmapped over triples and elements. This module measures the states and
actions it is given and imports no env: the learners measure their own rollouts with it
(``train.adaptive``), and ``pse_jax.quantify`` samples random-policy states for it
(``envs.rollout.sample_states``) and sweeps noise levels on the command line.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from pse_jax.symmetry import Group


class Breaking(NamedTuple):
    eps_mean: jax.Array  # mean reward gap less its sampling-noise floor, floored at 0
    eps_max: jax.Array  # largest raw gap of one triple (noise included)
    eps_floor: jax.Array  # mean gap between two independent estimates of the same R(s, a)
    eps_se: jax.Array  # standard error of the mean of (gap - floor) over triples: eps_mean's noise
    delta: jax.Array
    delta_se: jax.Array
    mmd2: jax.Array  # mean unbiased MMD^2 over triples (the permutation test's statistic)
    mmd2_se: jax.Array
    p_value: jax.Array
    bound: jax.Array
    bandwidth: jax.Array
    reward_std: (
        jax.Array
    )  # spread of per-step team rewards of both sides of the triples: the reward scale


class PerState(NamedTuple):
    """The breaking of each measured ``(s, a)`` (one triple per element and state), before it is
    averaged into ``Breaking``: ``[..., n]`` per element. ``pse.trust=local`` smooths these over
    the states a loss reads (``train.adaptive.local_trust``)."""

    eps: jax.Array  # reward gap less that state's noise floor (may be negative)
    mmd2: jax.Array  # unbiased MMD^2 of the state's next states against its image's


# ----------------------------------------------------------------------------------------------
# MMD
# ----------------------------------------------------------------------------------------------


def sq_dists(x, y):
    """Squared distances ``[m, n]`` between the rows of ``x [m, d]`` and ``y [n, d]``, from their
    Gram matrix (``|x|^2 + |y|^2 - 2 x.y``, one matrix product instead of an ``[m, n, d]``
    difference: 20x faster on the CPU for the measurement's sizes). Both are first centred on
    ``x``'s mean, which leaves distances unchanged and keeps the cancellation small; rounding
    below zero is clipped."""
    centre = x.mean(axis=0)
    x, y = x - centre, y - centre
    sq = jnp.sum(x * x, -1)[:, None] + jnp.sum(y * y, -1)[None, :] - 2.0 * x @ y.T
    return jnp.maximum(sq, 0.0)


def median_bandwidth(z):
    """Median pairwise distance of the rows of ``z`` (the median heuristic), floored at 1e-3."""
    n = z.shape[0]
    i, j = jnp.triu_indices(n, k=1)
    d = jnp.sqrt(sq_dists(z, z))[i, j]
    return jnp.maximum(jnp.median(d), 1e-3)


def mmd2_unbiased(x, y, bandwidth):
    """Unbiased MMD^2 of samples ``x [m, d]`` and ``y [n, d]`` with an RBF kernel."""
    gamma = 1.0 / (2.0 * bandwidth**2)
    kxx = jnp.exp(-gamma * sq_dists(x, x))
    kyy = jnp.exp(-gamma * sq_dists(y, y))
    kxy = jnp.exp(-gamma * sq_dists(x, y))
    m, n = x.shape[0], y.shape[0]
    sxx = (kxx.sum() - jnp.trace(kxx)) / (m * (m - 1))
    syy = (kyy.sum() - jnp.trace(kyy)) / (n * (n - 1))
    return sxx + syy - 2.0 * kxy.mean()


def _next(env, params, group, state, actions, keys, back):
    """Team rewards ``[K]`` and the breaking features ``[K, d]`` (``env.breaking_state``) of the
    next states of one ``(s, a)`` (before any reset), each next state first moved by the group
    element ``back``."""

    def one(k):
        _, nxt, reward, *_ = env.step(k, state, actions, params)
        return reward.mean(), env.breaking_state(env.transform_state(nxt, group, back))

    return jax.vmap(one)(keys)


def measure_triples(env, params, group: Group, states, actions, elements, key, samples: int):
    """Per-triple reward gaps ``eps [n]``, their noise floor ``[n]``, rewards ``[n, 2K]`` of both
    sides (their spread is the reward scale) and next states' breaking features ``x, y [n, K, d]``.

    Three independent sets of ``K`` keys: ``(s, a)`` with the first (rewards and next states
    ``x``), ``(gs, ga)`` with the second (rewards and next states, mapped back by ``g^-1``: ``y``),
    and ``(s, a)`` again with the third, whose reward gap to the first is the sampling noise floor.
    """

    def one(state, act, g, k):
        keys = jax.random.split(k, 3 * samples).reshape(3, samples, -1)
        gs = env.transform_state(state, group, g)
        ga = group.action_perm[g][act] if group.discrete else act @ group.action[g].T
        # one traced step for the three sides: (s, a), (gs, ga), (s, a) again
        triple = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b, a]), state, gs)
        back = jnp.stack([0, group.inverse[g], 0])  # (gs, ga)'s next states mapped back by g^-1
        rewards, (x, y, _) = jax.vmap(
            lambda st, ac, ks, b: _next(env, params, group, st, ac, ks, b)
        )(triple, jnp.stack([act, ga, act]), keys, back)
        r_x, r_y, r_x2 = rewards
        return (
            jnp.abs(r_x.mean() - r_y.mean()),
            jnp.abs(r_x.mean() - r_x2.mean()),
            jnp.concatenate([r_x, r_y]),
            x,
            y,
        )

    keys = jax.random.split(key, actions.shape[0])
    return jax.vmap(one)(states, actions, elements, keys)


def mmd2_from_kernel(k: jax.Array, m: int) -> jax.Array:
    """Unbiased MMD^2 of the first ``m`` rows against the rest, from their pooled kernel matrix
    ``k [m + n, m + n]`` (a permutation test then permutes indices instead of
    recomputing kernels)."""
    n = k.shape[0] - m
    kxx, kyy, kxy = k[:m, :m], k[m:, m:], k[:m, m:]
    sxx = (kxx.sum() - jnp.trace(kxx)) / (m * (m - 1))
    syy = (kyy.sum() - jnp.trace(kyy)) / (n * (n - 1))
    return sxx + syy - 2.0 * kxy.mean()


def _element_breaking(
    eps, floor, rewards, x, y, bandwidth, key, num_permutations: int, gamma: float
) -> tuple[Breaking, PerState]:
    """``Breaking`` of one group element from its triples (``x, y [n, K, d]``, see
    ``measure_triples``), and each triple's own numbers (``PerState``)."""
    n, samples = x.shape[0], x.shape[1]
    pooled = jnp.concatenate([x, y], axis=1)  # [n, 2K, d]
    kernels = jax.vmap(lambda z: jnp.exp(-sq_dists(z, z) / (2.0 * bandwidth**2)))(
        pooled
    )  # [n, 2K, 2K]
    mmd2 = jax.vmap(mmd2_from_kernel, in_axes=(0, None))(kernels, samples)
    stat = mmd2.mean()
    stat_se = mmd2.std() / jnp.sqrt(n)

    def permuted(k):
        perms = jax.vmap(lambda kk: jax.random.permutation(kk, 2 * samples))(jax.random.split(k, n))
        shuffled = jax.vmap(lambda km, p: km[p][:, p])(kernels, perms)
        return jax.vmap(mmd2_from_kernel, in_axes=(0, None))(shuffled, samples).mean()

    if num_permutations > 0:
        null = jax.lax.map(permuted, jax.random.split(key, num_permutations))
        p_value = (1.0 + jnp.sum(null >= stat)) / (num_permutations + 1.0)
    else:
        p_value = jnp.asarray(jnp.nan, jnp.float32)
    eps_mean = jnp.maximum(eps.mean() - floor.mean(), 0.0)
    delta = jnp.sqrt(jnp.maximum(stat, 0.0))
    return Breaking(
        eps_mean=eps_mean,
        eps_max=eps.max(),
        eps_floor=floor.mean(),
        eps_se=(eps - floor).std() / jnp.sqrt(n),
        delta=delta,
        delta_se=jnp.sqrt(jnp.maximum(stat + stat_se, 0.0)) - delta,
        mmd2=stat,
        mmd2_se=stat_se,
        p_value=p_value,
        bound=(eps_mean + gamma * delta) / (1.0 - gamma),
        bandwidth=jnp.asarray(bandwidth, jnp.float32),
        reward_std=rewards.std(),
    ), PerState(eps=eps - floor, mmd2=mmd2)


def measure_states(
    env,
    params,
    key,
    group: Group | None = None,
    *,
    states,
    actions=None,
    samples: int = 32,
    num_permutations: int = 200,
    gamma: float = 0.99,
    bandwidth=None,
) -> tuple[Breaking, PerState]:
    """Measure the symmetry breaking of ``env`` under ``params``, **per group element** (jittable):
    ``(Breaking [G], PerState [G, n])``, the second each measured state's own numbers
    (``measure`` returns the first alone).

    Every field of the result has a leading element axis ``[|G|]``: element ``g``'s numbers come
    from the same states and actions moved by ``g`` (vmapped over elements, with
    common random numbers, so elements are compared on the same triples). Element 0, the
    identity, is a null control: its delta is centred on zero by construction. Group elements do
    not break alike (a drift along x commutes with the reflection ``y -> -y``), which is why
    nothing is pooled here; ``pooled`` averages the non-identity elements when one number is
    wanted.

    ``env``: an ``envs.core.Environment``. ``states``: the env states measured (a pytree with a
    leading sample axis, e.g. an agent's own rollout); ``actions``: uniform draws from the action
    space when not given.
    ``num_permutations=0`` skips the permutation test (``p_value`` is nan). ``bandwidth``: the RBF
    bandwidth; the median heuristic over the sampled states' breaking features
    (``env.breaking_state``) when ``None`` (pass one value to compare several noise levels on one
    scale).
    """
    group = env.group() if group is None else group
    _, k_a, k_m, k_p = jax.random.split(key, 4)
    n = jax.tree_util.tree_leaves(states)[0].shape[0]
    if actions is None:
        actions = env.action_space.sample(k_a, (n, env.n_agents))
    if bandwidth is None:
        bandwidth = median_bandwidth(jax.vmap(env.breaking_state)(states))

    def element(g, k_perm):
        eps, floor, rewards, x, y = measure_triples(
            env, params, group, states, actions, jnp.full((n,), g, jnp.int32), k_m, samples
        )
        return _element_breaking(
            eps, floor, rewards, x, y, bandwidth, k_perm, num_permutations, gamma
        )

    return jax.vmap(element)(jnp.arange(group.size), jax.random.split(k_p, group.size))


def measure(env, params, key, group: Group | None = None, **kwargs) -> Breaking:
    """The per-element ``Breaking`` of ``measure_states`` (same arguments), without the numbers
    of each state."""
    return measure_states(env, params, key, group, **kwargs)[0]


def pooled(b: Breaking) -> Breaking:
    """One number per field from a per-element ``Breaking [..., G]``: the mean over the non-identity
    elements (the smallest p-value for ``p_value``, the largest gap for ``eps_max``; ``delta`` the
    root of the mean MMD^2)."""
    rest = jax.tree_util.tree_map(lambda x: x[..., 1:] if x.shape[-1] > 1 else x, b)
    out = jax.tree_util.tree_map(lambda x: x.mean(-1), rest)
    # the elements share their (s, a) side's samples, so their estimates are correlated: the mean
    # of their standard errors bounds the standard error of their mean from above
    mmd2_se, eps_se = rest.mmd2_se.mean(-1), rest.eps_se.mean(-1)
    delta = jnp.sqrt(jnp.maximum(out.mmd2, 0.0))
    return out._replace(
        eps_max=rest.eps_max.max(-1),
        p_value=rest.p_value.min(-1),
        delta=delta,
        mmd2_se=mmd2_se,
        eps_se=eps_se,
        delta_se=jnp.sqrt(jnp.maximum(out.mmd2 + mmd2_se, 0.0)) - delta,
    )


def exact_elements(b: Breaking, z: float = 3.0) -> jax.Array:
    """``[..., G]`` bool: the elements whose breaking is within the noise — no significant MMD^2
    (its ``z``-standard-error lower bound is at most zero: the rule ``pse.adaptive_trust`` uses,
    so these are the elements adaptive PSE trusts fully) and a reward gap within its noise floor
    (``eps_mean``, already floor-corrected, below 10 % of the per-step reward spread). The
    permutation p-value is reported beside it; with the elements sharing their ``(s, a)`` side's
    samples, their p-values move together, so one unlucky draw would flag several elements."""
    return (b.mmd2 - z * b.mmd2_se <= 0.0) & (b.eps_mean <= 0.1 * jnp.maximum(b.reward_std, 1e-6))


FIELDS = (
    "eps_mean",
    "eps_floor",
    "eps_se",
    "eps_max",
    "delta",
    "delta_se",
    "mmd2",
    "mmd2_se",
    "p_value",
    "bound",
)
