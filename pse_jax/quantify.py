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

Everything is jitted and vmapped over triples and elements; ``sweep`` vmaps over a stack of env
params (noise levels) in one call.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.core import AutoReset, Environment
from envs.rollout import random_policy, reset_envs, rollout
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
    reward_std: jax.Array  # spread of per-step team rewards of both sides of the triples: the reward scale


# ----------------------------------------------------------------------------------------------
# MMD
# ----------------------------------------------------------------------------------------------


def sq_dists(x, y):
    return jnp.sum(jnp.square(x[:, None, :] - y[None, :, :]), axis=-1)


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


# ----------------------------------------------------------------------------------------------
# Sampling
# ----------------------------------------------------------------------------------------------


def sample_states(env: Environment, params, key, num: int, horizon: int | None = None):
    """``num`` env states visited by the uniformly random policy (a random time of each rollout)."""
    wrapped = AutoReset(env)
    horizon = horizon or env.max_steps
    k_reset, k_roll, k_pick = jax.random.split(key, 3)
    envs = reset_envs(wrapped, k_reset, params, num)
    policy = random_policy(env.action_space, num, env.n_agents)
    # the states after steps 1..horizon (after any reset): drop the first state acted in
    *_, steps = rollout(wrapped, params, policy, envs, None, k_roll, horizon + 1, keep_states=True)
    states = jax.tree_util.tree_map(lambda x: x[1:], steps.env_state)  # [T, num, ...]
    pick = jax.random.randint(k_pick, (num,), 0, horizon)
    return jax.tree_util.tree_map(lambda x: x[pick, jnp.arange(num)], states)


def _next(env, params, state, actions, keys):
    """Team rewards ``[K]`` and next global states ``[K, d]`` (before any reset) of one ``(s, a)``."""

    def one(k):
        _, nxt, reward, *_ = env.step(k, state, actions, params)
        return reward.mean(), env.global_state(nxt)

    return jax.vmap(one)(keys)


def measure_triples(env: Environment, params, group: Group, states, actions, elements, key, samples: int):
    """Per-triple reward gaps ``eps [n]``, their noise floor ``[n]``, rewards ``[n, 2K]`` of both
    sides (their spread is the reward scale) and next states ``x, y [n, K, d]``.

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
        rewards, nxt = jax.vmap(lambda st, ac, ks: _next(env, params, st, ac, ks))(triple, jnp.stack([act, ga, act]), keys)
        r_x, r_y, r_x2 = rewards
        x, y = nxt[0], nxt[1] @ group.state[group.inverse[g]].T  # map (gs, ga)'s next states back by g^-1
        return jnp.abs(r_x.mean() - r_y.mean()), jnp.abs(r_x.mean() - r_x2.mean()), jnp.concatenate([r_x, r_y]), x, y

    keys = jax.random.split(key, actions.shape[0])
    return jax.vmap(one)(states, actions, elements, keys)


def mmd2_from_kernel(k: jax.Array, m: int) -> jax.Array:
    """Unbiased MMD^2 of the first ``m`` rows against the rest, from their pooled kernel matrix
    ``k [m + n, m + n]`` (a permutation test then permutes indices instead of recomputing kernels)."""
    n = k.shape[0] - m
    kxx, kyy, kxy = k[:m, :m], k[m:, m:], k[:m, m:]
    sxx = (kxx.sum() - jnp.trace(kxx)) / (m * (m - 1))
    syy = (kyy.sum() - jnp.trace(kyy)) / (n * (n - 1))
    return sxx + syy - 2.0 * kxy.mean()


def _element_breaking(eps, floor, rewards, x, y, bandwidth, key, num_permutations: int, gamma: float) -> Breaking:
    """``Breaking`` of one group element from its triples (``x, y [n, K, d]``, see ``measure_triples``)."""
    n, samples = x.shape[0], x.shape[1]
    pooled = jnp.concatenate([x, y], axis=1)  # [n, 2K, d]
    kernels = jax.vmap(lambda z: jnp.exp(-sq_dists(z, z) / (2.0 * bandwidth**2)))(pooled)  # [n, 2K, 2K]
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
    )


def measure(
    env: Environment,
    params,
    key,
    group: Group | None = None,
    states=None,
    actions=None,
    num_samples: int = 128,
    samples: int = 32,
    num_permutations: int = 200,
    gamma: float = 0.99,
    bandwidth=None,
) -> Breaking:
    """Measure the symmetry breaking of ``env`` under ``params``, **per group element** (jittable).

    Every field of the result has a leading element axis ``[|G|]``: element ``g``'s numbers come
    from the same ``num_samples`` states and actions moved by ``g`` (vmapped over elements, with
    common random numbers, so elements are compared on the same triples). Element 0, the
    identity, is a null control: its delta is centred on zero by construction. Group elements do
    not break alike (a drift along x commutes with the reflection ``y -> -y``), which is why
    nothing is pooled here; ``pooled`` averages the non-identity elements when one number is
    wanted.

    ``states``/``actions``: the states and actions measured (e.g. an agent's own rollout);
    sampled from random-policy rollouts and uniform actions when not given.
    ``num_permutations=0`` skips the permutation test (``p_value`` is nan). ``bandwidth``: the RBF
    bandwidth; the median heuristic over the sampled states' global states when ``None`` (pass
    one value to compare several noise levels on one scale).
    """
    group = env.group() if group is None else group
    k_s, k_a, k_m, k_p = jax.random.split(key, 4)
    if states is None:
        states = sample_states(env, params, k_s, num_samples)
    n = jax.tree_util.tree_leaves(states)[0].shape[0]
    if actions is None:
        actions = env.action_space.sample(k_a, (n, env.n_agents))
    if bandwidth is None:
        bandwidth = median_bandwidth(jax.vmap(env.global_state)(states))

    def element(g, k_perm):
        eps, floor, rewards, x, y = measure_triples(
            env, params, group, states, actions, jnp.full((n,), g, jnp.int32), k_m, samples
        )
        return _element_breaking(eps, floor, rewards, x, y, bandwidth, k_perm, num_permutations, gamma)

    return jax.vmap(element)(jnp.arange(group.size), jax.random.split(k_p, group.size))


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
        eps_max=rest.eps_max.max(-1), p_value=rest.p_value.min(-1), delta=delta, mmd2_se=mmd2_se, eps_se=eps_se,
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


def sweep(env: Environment, stacked_params, key, **kwargs) -> Breaking:
    """``measure`` at several env params (a pytree with a leading level axis) in one vmapped call.

    All levels share the states' bandwidth of the first level, so their deltas are on one scale.
    """
    first = jax.tree_util.tree_map(lambda x: x[0], stacked_params)
    k_bw, k = jax.random.split(key)
    if kwargs.get("bandwidth") is None:
        states = sample_states(env, first, k_bw, kwargs.get("num_samples", 128))
        kwargs["bandwidth"] = median_bandwidth(jax.vmap(env.global_state)(states))
    return jax.vmap(lambda p: measure(env, p, k, **kwargs))(stacked_params)


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------

FIELDS = ("eps_mean", "eps_floor", "eps_se", "eps_max", "delta", "delta_se", "mmd2", "mmd2_se", "p_value", "bound")


def run_sweeps(env: Environment, levels, key, num_samples=64, samples=32, permutations=200, gamma=0.99, group=None):
    """``[(label, {field: [level][element]}, {field: [level]})]`` for each of the env's noise
    sweeps, one compiled call each: per-element tables and their pooled (non-identity mean) rows."""
    out = []
    for label, sweep_env, stacked in env.noise_sweeps(levels):
        g = sweep_env.group(group)
        fn = jax.jit(
            lambda p, k, e=sweep_env, g=g: sweep(
                e, p, k, group=g, num_samples=num_samples, samples=samples, num_permutations=permutations,
                gamma=gamma,
            )
        )
        result = fn(stacked, key)
        exact = jax.device_get(exact_elements(result))
        result, summary = jax.device_get((result, pooled(result)))
        per_element = {f: getattr(result, f).tolist() for f in FIELDS}
        per_element["exact"] = exact.tolist()
        out.append((label, per_element, {f: [float(x) for x in getattr(summary, f)] for f in FIELDS}))
    return out


def format_table(label: str, levels, table: dict) -> str:
    """The pooled table (one row per level, the mean over non-identity elements)."""
    lines = [
        f"{label}: mean over the non-identity elements",
        f"  {'level':>6} {'eps':>8} {'(floor)':>8} {'delta ± se':>17} {'MMD² ± se':>19} {'min p':>6} {'bound':>9}",
    ]
    for i, level in enumerate(levels):
        lines.append(
            f"  {level:>6g} {table['eps_mean'][i]:>8.4f} {table['eps_floor'][i]:>8.4f} "
            f"{table['delta'][i]:>8.4f} ± {table['delta_se'][i]:<6.4f} "
            f"{table['mmd2'][i]:>9.5f} ± {table['mmd2_se'][i]:<7.5f} {table['p_value'][i]:>6.3f} {table['bound'][i]:>9.3f}"
        )
    return "\n".join(lines)


def format_elements(label: str, levels, names, table: dict) -> str:
    """Per element: delta (p-value) at every level, ``*`` where the element is exact within the
    noise (``exact_elements``), and which elements are exact at every level."""
    width = 15
    lines = [f"{label}: per element, delta (p); * exact within the noise (MMD² < 3 s.e., eps within its floor)"]
    lines.append(f"  {'level':>6} " + " ".join(f"{n:>{width}}" for n in names))
    for i, level in enumerate(levels):
        cells = []
        for j in range(len(names)):
            mark = "*" if table["exact"][i][j] else " "
            cells.append(f"{table['delta'][i][j]:.4f} ({table['p_value'][i][j]:.3f}){mark}".rjust(width))
        lines.append(f"  {level:>6g} " + " ".join(cells))
    always = [n for j, n in enumerate(names) if j > 0 and all(row[j] for row in table["exact"])]
    broken = [n for j, n in enumerate(names) if j > 0 and not any(row[j] for row in table["exact"][1:])]
    lines.append(f"  exact at every level: {', '.join(always) or 'none but the identity'}")
    if len(levels) > 1:
        lines.append(f"  broken at every level above the first: {', '.join(broken) or 'none'}")
    return "\n".join(lines)


def plot(results, levels, path, names=None) -> None:
    """Pooled delta and bound per sweep (left, middle) and per-element delta of the first sweep (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_d, ax_b, ax_e) = plt.subplots(1, 3, figsize=(13, 3.4))
    for label, _, table in results:
        ax_d.errorbar(levels, table["delta"], yerr=table["delta_se"], marker="o", capsize=3, label=label)
        ax_b.plot(levels, table["bound"], marker="o", label=label)
    label0, elements, _ = results[0]
    delta = np.asarray(elements["delta"])  # [level, element]
    se = np.asarray(elements["delta_se"])
    names = names or [str(j) for j in range(delta.shape[1])]
    for j in range(1, delta.shape[1]):
        ax_e.errorbar(levels, delta[:, j], yerr=se[:, j], marker="o", capsize=2, label=names[j])
    ax_d.set_title("delta, mean over elements")
    ax_b.set_title("Proposition-1 bound (eps + γ delta)/(1 − γ)")
    ax_e.set_title(f"delta per element: {label0}", fontsize=9)
    for ax in (ax_d, ax_b, ax_e):
        ax.set_xlabel("noise level")
        ax.grid(alpha=0.3)
    ax_d.legend(fontsize=7)
    ax_e.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    import datetime
    import json
    import sys
    import time
    from pathlib import Path

    from pse_jax.errors import ConfigError
    from pse_jax.experiment import UsageError, compose, make_env

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        conf = compose(argv, "quantify")
        env, _ = make_env(conf["env"])
        levels = conf["levels"] if conf["levels"] is not None else list(env.noise_levels)
        if not levels:
            raise UsageError(f"env {conf['env']['name']!r} declares no noise levels: pass levels=[...]")
        for k in ("num_samples", "samples", "permutations"):
            if not isinstance(conf[k], int) or conf[k] < 2:
                raise UsageError(f"{k} must be an integer >= 2, got {conf[k]!r}")
        if not 0 < conf["gamma"] < 1:
            raise UsageError(f"gamma must be in (0, 1), got {conf['gamma']}")
        try:
            env.noise_sweeps(levels)  # validates every level (e.g. a wildlife level above 9)
        except ConfigError as e:
            raise UsageError(str(e)) from None
        except NotImplementedError:
            raise UsageError(f"env {conf['env']['name']!r} declares no noise model to sweep: quantify needs "
                             "env=wildlife, cooperative_navigation, predator_prey or formation") from None
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(conf["out"]) if conf.get("out") else Path("quantify") / f"{conf['env']['name']}-{stamp}"
    out.mkdir(parents=True, exist_ok=True)
    group = env.group()
    print(
        f"pse_jax.quantify: env={conf['env']['name']} group {', '.join(group.names)} | levels {levels} | "
        f"{conf['num_samples']} (s, a) pairs x every element x {conf['samples']} next states per side, "
        f"{conf['permutations']} permutations | gamma {conf['gamma']}",
        flush=True,
    )
    t0 = time.time()
    results = run_sweeps(
        env, levels, jax.random.PRNGKey(conf["seed"]), conf["num_samples"], conf["samples"], conf["permutations"],
        conf["gamma"],
    )
    for label, elements, table in results:
        print(format_table(label, levels, table))
        print(format_elements(label, levels, group.names, elements))
    print("eps: mean reward gap less its noise floor; delta: root of the mean unbiased MMD² (RBF, median "
          "bandwidth of the first level); p: permutation test of MMD² = 0; bound: (eps + γ delta)/(1 − γ)")
    sweeps = {label: {"pooled": t, "elements": e} for label, e, t in results}
    with open(out / "table.json", "w") as f:
        json.dump({"config": conf, "levels": levels, "elements": list(group.names), "sweeps": sweeps}, f, indent=2)
    plot(results, levels, out / "breaking.png", list(group.names))
    print(f"{time.time() - t0:.0f}s | table {out / 'table.json'} | plot {out / 'breaking.png'}")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
