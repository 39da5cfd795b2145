"""``python -m pse_jax.evaluate RUN [episodes=1000] [greedy=true] [env.noise=5 ...]``: a trained
policy on fresh episodes. ``RUN`` is a ``train`` run folder or a sweep's cell folder
(``<sweep>/cells/<name>``, whose policy lives in its compiled group's checkpoint).

Restores every seed's policy from the run's latest good checkpoint and runs ``episodes``
episodes per seed, all seeds and episodes in one jitted, vmapped call: ``episodes`` envs per
seed, each counted for its first episode only (every env finishes one within the time limit).
``greedy=true`` (the default) acts without exploration (``Learner.greedy``: the most likely
action, the Gaussian mean, QMIX's argmax); ``greedy=false`` samples as in training
(``Learner.explore``: the policy's distribution, QMIX's final epsilon, MADDPG's exploration
noise). ``env.<field>=<value>`` evaluates under other env parameters than the run trained with
(robustness: trained at noise 0, evaluated at noise 5), as long as the networks can read the
env (same agents, observation, state and actions).

Prints per seed and over seeds (mean and 95 % t-interval, ``pse_jax.intervals``) the episode
return, length and the task's metrics, and writes them to ``RUN/eval/<name>-update<U>.json``
(``U``: the checkpoint's update: evaluating again after more training keeps the first file). A
metric the env counts per step (``Environment.rate_metrics``) is also given as its share of the
episode's steps, ``<name>_rate``: formation's ``risky_states_rate`` is the supplement's risky-state
rate.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

from pse_jax.cli import run_command
from pse_jax.experiment import UsageError
from pse_jax.runs import find_evaluation  # noqa: F401 (stats reads evaluations through it)


@dataclasses.dataclass(frozen=True)
class EvalOptions:
    """``evaluate``'s own options (``env.<field>=`` overrides besides)."""

    episodes: int = 1000  # fresh episodes per seed, all in one vmapped call
    greedy: bool = True  # act without exploration; false: sample as in training
    seed: int = 0  # key of the episodes' resets and of the exploring policy's draws


OPTIONS = dataclasses.asdict(EvalOptions())  # the defaults
USAGE = (
    "usage: python -m pse_jax.evaluate RUN [episodes=1000] [greedy=true|false] [seed=0] "
    "[env.<field>=<value> ...]"
)


def parse(argv: list[str]) -> tuple[Path, dict, list[str]]:
    """``(run folder, options, env overrides)`` from the command line;
    ``UsageError`` for bad input."""
    if (
        not argv or argv[0].startswith("-") or ("=" in argv[0] and not Path(argv[0]).is_dir())
    ):  # a cell: pse=pse
        raise UsageError(f"the first argument is the run folder ({USAGE})")
    options, env = dict(OPTIONS), []
    for arg in argv[1:]:
        key, eq, value = arg.partition("=")
        if not eq:
            raise UsageError(f"{arg!r} is not key=value ({USAGE})")
        if key.startswith("env."):
            env.append(arg)
        elif key == "greedy":
            if value.lower() not in ("true", "false"):
                raise UsageError(f"greedy must be true or false, got {value!r}")
            options["greedy"] = value.lower() == "true"
        elif key in ("episodes", "seed"):
            try:
                options[key] = int(value)
            except ValueError:
                raise UsageError(f"{key} must be a whole number, got {value!r}") from None
            if key == "episodes" and options[key] < 1:
                raise UsageError(f"episodes must be >= 1, got {options[key]}")
        else:
            raise UsageError(
                f"unknown option {key!r}: choose from {', '.join(OPTIONS)} or env.<field> ({USAGE})"
            )
    return Path(argv[0]), options, env


def episode_program(learner, env, env_params, episodes: int, greedy: bool):
    """``run(state, key) -> {metric: [episodes]}`` for one seed's learner state: ``episodes``
    envs from their first reset to the end of their first episode (``env.max_steps`` steps, the
    time limit), the policy vmapped over the envs."""
    import jax
    import jax.numpy as jnp

    from envs.core import AutoReset
    from envs.rollout import reset_envs, rollout

    wrapped = AutoReset(env)

    def run(state, key):
        carry, act = (learner.greedy if greedy else learner.explore)(state)
        step = jax.vmap(act)
        carry = jax.tree_util.tree_map(lambda c: jnp.broadcast_to(c, (episodes,) + c.shape), carry)

        def policy(carry, key, obs, starts):
            if greedy:
                carry, action = step(carry, obs)
            else:
                carry, action = step(carry, jax.random.split(key, episodes), obs)
            return carry, action, None

        k_reset, k_run = jax.random.split(key)
        envs = reset_envs(wrapped, k_reset, env_params, episodes)
        *_, steps = rollout(wrapped, env_params, policy, envs, carry, k_run, env.max_steps)
        done = steps.info["done"]  # [T, E]
        first = jnp.argmax(done, axis=0)  # each env's first episode end
        at = lambda x: jnp.take_along_axis(x, first[None], axis=0)[0]  # noqa: E731
        ep = steps.info["episode"]
        out = {
            "episode_return": at(ep.episode_return),
            "episode_length": at(ep.episode_length).astype(jnp.float32),
        }
        out.update({k: at(v) for k, v in ep.metrics.items()})
        out.update({f"{k}_rate": out[k] / out["episode_length"] for k in env.rate_metrics})
        out["finished"] = done.any(axis=0)
        return out

    return run


def _check_fits(compiled, episodes: int, seeds: int) -> None:
    """Refuse (``UsageError``) an evaluation whose XLA memory plan does not fit in this machine's
    memory (``pse_jax.memory``), naming how many episodes per seed would."""
    from pse_jax.memory import MEMORY_SHARE, how_many_fit, physical_memory, planned_bytes

    total = planned_bytes(compiled)
    fits = how_many_fit(total, episodes)
    if fits is None:
        return
    physical = physical_memory()
    raise UsageError(
        f"{episodes:,} episodes per seed ({seeds} seeds) would take about {total / 2**30:.1f} GiB, "
        f"more than {MEMORY_SHARE:.0%} of this machine's {physical / 2**30:.0f} GiB: at most "
        f"{fits:,} episodes per seed fit at once (lower episodes=)"
    )


def evaluate(
    run_dir: Path,
    episodes: int = 1000,
    greedy: bool = True,
    seed: int = 0,
    env_overrides: list[str] = (),
    out=None,
) -> dict:
    """Evaluate every seed of the run in ``run_dir`` (module docstring); returns what it writes."""
    out = out or sys.stdout
    import jax
    import numpy as np

    from envs.core import bounds_of
    from pse_jax.intervals import MIN_SEEDS, NO_INTERVAL, format_interval, mean_interval
    from pse_jax.trained import env_under, load_trained

    run = load_trained(run_dir)
    if not greedy and run.learner.explore is None:
        raise UsageError(
            f"greedy=false: the {run.exp.conf['alg']['name']} learner has no exploring policy to "
            "sample"
        )
    env, env_params, applied = env_under(run, list(env_overrides))
    program = jax.jit(jax.vmap(episode_program(run.learner, env, env_params, episodes, greedy)))
    keys = jax.random.split(jax.random.PRNGKey(seed), run.seeds)
    print(
        f"pse_jax evaluate: {run_dir} at update {run.update}, {run.seeds} seeds x {episodes} "
        f"episodes, {'greedy' if greedy else 'exploring'} policy"
        + (f", {' '.join(applied)}" if applied else ""),
        file=out,
        flush=True,
    )
    compiled = program.lower(run.states, keys).compile()
    _check_fits(compiled, episodes, run.seeds)
    per_episode = jax.tree_util.tree_map(np.asarray, compiled(run.states, keys))
    if not per_episode.pop("finished").all():
        raise RuntimeError("an evaluation env did not finish its episode within the time limit")
    per_seed = {k: v.mean(axis=1) for k, v in per_episode.items()}
    over = {}
    for k, v in per_seed.items():
        bounds = bounds_of(env, k)
        mean, low, high = mean_interval(v, bounds=bounds)
        over[k] = {"mean": mean, "ci95": [low, high], **({"range": list(bounds)} if bounds else {})}
    name = "-".join(
        ["greedy" if greedy else "explore", *applied, f"episodes{episodes}", f"seed{seed}"]
    )
    record = {
        "run": str(run_dir),
        "update": run.update,
        "seeds": run.seeds,
        "episodes_per_seed": episodes,
        "policy": "greedy" if greedy else "explore",
        "env_overrides": applied,
        "seed": seed,
        "per_seed": {k: v.tolist() for k, v in per_seed.items()},
        "over_seeds": over,
        "interval": "95 % Student-t interval of the mean over seeds, inside the metric's range",
    }
    path = (
        Path(run_dir) / "eval" / f"{name}-update{run.update}.json"
    )  # a later checkpoint: a new file
    path.parent.mkdir(exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=1))
    tmp.replace(path)
    width = max(len(k) for k in over)
    for k, v in over.items():
        print(
            f"  {k:<{width}}  {v['mean']:9.3f}  {format_interval(*v['ci95'])}   per seed: "
            + " ".join(f"{x:.3f}" for x in per_seed[k]),
            file=out,
        )
    if run.seeds < MIN_SEEDS:
        print(f"  ({run.seeds} seeds: {NO_INTERVAL}; train with seeds=8 to compare)", file=out)
    print(f"-> {path}", file=out, flush=True)
    return record


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in ("-h", "--help"):
        from pse_jax.options_help import STYLES, dataclass_help

        print(f"{__doc__.strip()}\n\n{USAGE}\n{STYLES}\n")
        print(dataclass_help("evaluate options", EvalOptions))
        print(
            "  env.<field>=<value>  evaluate under other env params (`python -m pse_jax.train "
            "--help env=<env>` lists them)"
        )
        return 0

    def action():
        run_dir, options, env = parse(argv)
        evaluate(run_dir, options["episodes"], options["greedy"], options["seed"], env)

    return run_command(action)


if __name__ == "__main__":
    sys.exit(main())
