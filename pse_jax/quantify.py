"""``python -m pse_jax.quantify``: how broken is each task's symmetry, per group element, at every
noise level (eps, delta and the Proposition-1 bound: ``pse_jax.breaking``).

``measure`` and ``sweep`` measure random-policy states (``envs.rollout.sample_states``) when no
states are given; ``run_sweeps`` measures every noise sweep an env declares in one compiled call
each, and ``main`` prints and stores the tables and a figure.
"""

from __future__ import annotations

import jax
import numpy as np

from envs.core import Environment
from envs.rollout import sample_states
from pse_jax import breaking
from pse_jax.breaking import FIELDS, Breaking, exact_elements, median_bandwidth, pooled
from pse_jax.symmetry import Group

USAGE = """``python -m pse_jax.quantify env=wildlife [levels=[0,3,6,9]] [env.group=d4] ...``: how
broken each group element's symmetry is at every noise level of a task, measured on random-policy
states: eps (reward), delta (the next-state MMD, with a permutation test) and the Proposition-1
bound per element. Prints the table and writes table.json and breaking.png to out=."""

__all__ = ["Breaking", "exact_elements", "measure", "pooled", "run_sweeps", "sweep"]


def measure(
    env: Environment,
    params,
    key,
    group: Group | None = None,
    states=None,
    num_samples: int = 128,
    **kwargs,
) -> Breaking:
    """``pse_jax.breaking.measure``, on ``num_samples`` random-policy states when ``states`` is not
    given (a state at a random time of each rollout, ``envs.rollout.sample_states``)."""
    if states is None:
        states = sample_states(env, params, jax.random.split(key, 4)[0], num_samples)
    return breaking.measure(env, params, key, group, states=states, **kwargs)


def sweep(env: Environment, stacked_params, key, **kwargs) -> Breaking:
    """``measure`` at several env params (a pytree with a leading level axis) in one vmapped call.

    All levels share the states' bandwidth of the first level, so their deltas are on one scale.
    """
    first = jax.tree_util.tree_map(lambda x: x[0], stacked_params)
    k_bw, k = jax.random.split(key)
    if kwargs.get("bandwidth") is None:
        states = sample_states(env, first, k_bw, kwargs.get("num_samples", 128))
        kwargs["bandwidth"] = median_bandwidth(jax.vmap(env.breaking_state)(states))
    return jax.vmap(lambda p: measure(env, p, k, **kwargs))(stacked_params)


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------


def run_sweeps(
    env: Environment,
    levels,
    key,
    num_samples=64,
    samples=32,
    permutations=200,
    gamma=0.99,
    group=None,
):
    """``[(label, {field: [level][element]}, {field: [level]})]`` for each of the env's noise
    sweeps, one compiled call each: per-element tables and their pooled (non-identity mean) rows."""
    out = []
    for label, sweep_env, stacked in env.noise_sweeps(levels):
        g = sweep_env.group(group)
        fn = jax.jit(
            lambda p, k, e=sweep_env, g=g: sweep(
                e,
                p,
                k,
                group=g,
                num_samples=num_samples,
                samples=samples,
                num_permutations=permutations,
                gamma=gamma,
            )
        )
        result = fn(stacked, key)
        exact = jax.device_get(exact_elements(result))
        result, summary = jax.device_get((result, pooled(result)))
        per_element = {f: getattr(result, f).tolist() for f in FIELDS}
        per_element["exact"] = exact.tolist()
        out.append(
            (label, per_element, {f: [float(x) for x in getattr(summary, f)] for f in FIELDS})
        )
    return out


def format_table(label: str, levels, table: dict) -> str:
    """The pooled table (one row per level, the mean over non-identity elements)."""
    lines = [
        f"{label}: mean over the non-identity elements",
        f"  {'level':>6} {'eps':>8} {'(floor)':>8} {'delta ± se':>17} {'MMD² ± se':>19} "
        f"{'min p':>6} {'bound':>9}",
    ]
    for i, level in enumerate(levels):
        lines.append(
            f"  {level:>6g} {table['eps_mean'][i]:>8.4f} {table['eps_floor'][i]:>8.4f} "
            f"{table['delta'][i]:>8.4f} ± {table['delta_se'][i]:<6.4f} {table['mmd2'][i]:>9.5f} ± "
            f"{table['mmd2_se'][i]:<7.5f} {table['p_value'][i]:>6.3f} {table['bound'][i]:>9.3f}"
        )
    return "\n".join(lines)


def format_elements(label: str, levels, names, table: dict) -> str:
    """Per element: delta (p-value) at every level, ``*`` where the element is exact within the
    noise (``exact_elements``), and which elements are exact at every level."""
    width = 15
    lines = [
        f"{label}: per element, delta (p); * exact within the noise (MMD² < 3 s.e., eps within its "
        "floor)"
    ]
    lines.append(f"  {'level':>6} " + " ".join(f"{n:>{width}}" for n in names))
    for i, level in enumerate(levels):
        cells = []
        for j in range(len(names)):
            mark = "*" if table["exact"][i][j] else " "
            cells.append(
                f"{table['delta'][i][j]:.4f} ({table['p_value'][i][j]:.3f}){mark}".rjust(width)
            )
        lines.append(f"  {level:>6g} " + " ".join(cells))
    always = [n for j, n in enumerate(names) if j > 0 and all(row[j] for row in table["exact"])]
    broken = [
        n for j, n in enumerate(names) if j > 0 and not any(row[j] for row in table["exact"][1:])
    ]
    lines.append(f"  exact at every level: {', '.join(always) or 'none but the identity'}")
    if len(levels) > 1:
        lines.append(f"  broken at every level above the first: {', '.join(broken) or 'none'}")
    return "\n".join(lines)


def plot(results, levels, path, names=None) -> None:
    """Pooled delta and bound per sweep (left, middle) and per-element delta of the
    first sweep (right)."""
    from matplotlib.figure import Figure  # not pyplot: the host's backend stays as it is

    fig = Figure(figsize=(13, 3.4))
    (ax_d, ax_b, ax_e) = fig.subplots(1, 3)
    for label, _, table in results:
        ax_d.errorbar(
            levels, table["delta"], yerr=table["delta_se"], marker="o", capsize=3, label=label
        )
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


def _main(argv) -> None:
    import datetime
    import json
    import sys
    import time
    from pathlib import Path

    from pse_jax.errors import ConfigError
    from pse_jax.experiment import UsageError, compose, make_env

    argv = list(sys.argv[1:] if argv is None else argv)
    if "--help" in argv or "-h" in argv:
        from pse_jax.options_help import quantify_help

        print(quantify_help(USAGE, [a for a in argv if a not in ("--help", "-h")]))
        return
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
        raise UsageError(
            f"env {conf['env']['name']!r} declares no noise model to sweep: quantify needs "
            "env=wildlife, cooperative_navigation, predator_prey or formation"
        ) from None

    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = (
        Path(conf["out"])
        if conf.get("out")
        else Path("quantify") / f"{conf['env']['name']}-{stamp}"
    )
    out.mkdir(parents=True, exist_ok=True)
    group = env.group()
    print(
        f"pse_jax.quantify: env={conf['env']['name']} group {', '.join(group.names)} | levels "
        f"{levels} | {conf['num_samples']} (s, a) pairs x every element x {conf['samples']} next "
        f"states per side, {conf['permutations']} permutations | gamma {conf['gamma']}",
        flush=True,
    )
    t0 = time.time()
    results = run_sweeps(
        env,
        levels,
        jax.random.PRNGKey(conf["seed"]),
        conf["num_samples"],
        conf["samples"],
        conf["permutations"],
        conf["gamma"],
    )
    for label, elements, table in results:
        print(format_table(label, levels, table))
        print(format_elements(label, levels, group.names, elements))
    print(
        "eps: mean reward gap less its noise floor; delta: root of the mean unbiased MMD² (RBF, "
        "median bandwidth of the first level); p: permutation test of MMD² = 0; "
        "bound: (eps + γ delta)/(1 − γ)"
    )
    sweeps = {label: {"pooled": t, "elements": e} for label, e, t in results}
    with open(out / "table.json", "w") as f:
        json.dump(
            {"config": conf, "levels": levels, "elements": list(group.names), "sweeps": sweeps},
            f,
            indent=2,
        )
    plot(results, levels, out / "breaking.png", list(group.names))
    print(f"{time.time() - t0:.0f}s | table {out / 'table.json'} | plot {out / 'breaking.png'}")


def main(argv=None) -> int:
    from pse_jax.cli import run_command

    return run_command(lambda: _main(argv))


if __name__ == "__main__":
    import sys

    sys.exit(main())
