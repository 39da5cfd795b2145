"""Environment throughput: env steps per second of every registered env at 1 to 8192 parallel envs.

What is timed: one ``jax.jit`` call that runs ``lax.scan`` over ``T`` steps of
``AutoReset(env).step_envs`` over ``N`` envs (the training rollout's step), with uniformly random
actions drawn inside the scan. One env step is all agents of one env acting once, so a call is
``N * T`` env steps. The carry holds the observations and a running reward sum, so XLA cannot drop
the observation or reward computation. Beside it, interleaved call by call, the same scan of the
env's raw ``vmap(step)`` without auto-reset (episodes run on past their end): the ratio is what
auto-reset costs (resets of the done envs, episode statistics). Neither computes the global
state (the rollout does, for the critic, with or without auto-reset).

How: the initial states come from a separately jitted reset (not timed). Compilation is timed on
its own (``.lower(...).compile()``); the compiled call is then run ``repeats`` times on the same
inputs, each until ``block_until_ready``, and the median is reported. ``T`` shrinks as ``N`` grows
so that every call does a similar amount of work.

JaxMARL: when ``import jaxmarl`` works, ``MPE_simple_spread_v3`` and ``MPE_simple_tag_v3`` (its
built-in auto-reset ``step``, discrete actions) are timed the same way, interleaved call by call
with our ``cooperative_navigation`` and ``predator_prey``, and the ratio ours/theirs of steps/s is
printed; our env is also timed at noise 1, where MPE draws its Gaussian ground noise (at noise 0
the draw is skipped when the params are shared by the batch, as here; in training the runs'
params are a vmap axis and the draw always happens, so the noise-1 rate is the training one). The
dynamics differ (JaxMARL follows PettingZoo's continuous physics with velocities and damping and in
simple_tag also steps the prey as an agent; ours are discrete moves with scripted prey), so the
ratio compares implementations of similar tasks, not the same computation.

    python benchmarks/env_throughput.py [--quick] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from _common import (
    benchmark_envs,
    machine,
    print_machine,
    table,
)  # benchmarks/ is on sys.path when run as a script

from envs.core import AutoReset, Box, Discrete, make

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "env_throughput.json"
THEIRS = {"cooperative_navigation": "MPE_simple_spread_v3", "predator_prey": "MPE_simple_tag_v3"}

FULL = dict(sizes=(1, 64, 1024, 8192), work=2**18, min_t=32, max_t=1000, repeats=7)
QUICK = dict(sizes=(256,), work=2**13, min_t=16, max_t=100, repeats=3)


def rate(x: float) -> str:
    return f"{x / 1e6:.2f}M" if x >= 1e6 else f"{x / 1e3:.1f}k"


# ----------------------------------------------------------------------------------------------
# Timing
# ----------------------------------------------------------------------------------------------


class Runner:
    """A compiled ``scan`` of ``T`` batched steps and its inputs, ready to time."""

    def __init__(self, reset, step, sample_actions, num_envs: int, steps: int, seed: int = 0):
        def rollout(key, state, obs):
            def body(carry, _):
                key, state, obs, total = carry
                key, k_act, k_step = jax.random.split(key, 3)
                actions = sample_actions(k_act, num_envs)
                obs, state, reward = step(k_step, state, actions)
                total = total + sum(jnp.sum(r) for r in jax.tree_util.tree_leaves(reward))
                return (key, state, obs, total), None

            (key, state, obs, total), _ = jax.lax.scan(
                body, (key, state, obs, jnp.zeros(())), None, steps
            )
            return state, obs, total

        key_reset, self.key = jax.random.split(jax.random.PRNGKey(seed))
        self.obs, self.state = jax.block_until_ready(
            jax.jit(reset)(jax.random.split(key_reset, num_envs))
        )
        t = time.perf_counter()
        self.compiled = jax.jit(rollout).lower(self.key, self.state, self.obs).compile()
        self.compile_s = time.perf_counter() - t
        self.env_steps = num_envs * steps
        jax.block_until_ready(self.compiled(self.key, self.state, self.obs))  # warm-up, not counted
        self.times: list[float] = []

    def time_once(self) -> float:
        t = time.perf_counter()
        jax.block_until_ready(self.compiled(self.key, self.state, self.obs))
        self.times.append(time.perf_counter() - t)
        return self.times[-1]

    def result(self) -> dict:
        med = statistics.median(self.times)
        return {
            "steps_per_s": self.env_steps / med,
            "median_call_s": med,
            "compile_s": self.compile_s,
            "env_steps_per_call": self.env_steps,
            "call_s": self.times,
        }


def ours(name: str, auto_reset: bool = True, **options):
    """Our env's batched step: ``AutoReset.step_envs`` (as in training), or the
    raw ``vmap(step)``."""
    env = make(name, **options)
    wrapped, params = AutoReset(env), env.default_params()
    space = env.action_space

    def reset(keys):
        obs, state = jax.vmap(wrapped.reset, in_axes=(0, None))(keys, params)
        return obs, (state if auto_reset else state.env_state)

    def step(key, state, actions):
        if auto_reset:  # as the rollout does: a key per env, one for the resets
            k_step, k_reset = jax.random.split(key)
            obs, state, reward, _, _, _ = wrapped.step_envs(
                jax.random.split(k_step, len(actions)), state, actions, params, k_reset
            )
        else:
            keys = jax.random.split(key, len(actions))
            obs, state, reward, _, _, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                keys, state, actions, params
            )
        return obs, state, reward

    def sample_actions(key, n):
        if isinstance(space, Discrete):
            return jax.random.randint(key, (n, env.n_agents), 0, space.n)
        assert isinstance(space, Box)
        return jax.random.uniform(
            key, (n, env.n_agents) + tuple(space.shape), minval=space.low, maxval=space.high
        )

    return reset, step, sample_actions, env.n_agents


def theirs(name: str):
    import jaxmarl

    env = jaxmarl.make(name)
    agents = list(env.agents)
    n_actions = {a: env.action_space(a).n for a in agents}

    def reset(keys):
        return jax.vmap(env.reset)(keys)

    def step(key, state, actions):
        keys = jax.random.split(key, len(jax.tree_util.tree_leaves(actions)[0]))
        obs, state, reward, _, _ = jax.vmap(env.step)(keys, state, actions)
        return obs, state, reward

    def sample_actions(key, n):
        keys = jax.random.split(key, len(agents))
        return {a: jax.random.randint(k, (n,), 0, n_actions[a]) for a, k in zip(agents, keys)}

    return reset, step, sample_actions, len(agents)


def steps_for(num_envs: int, cfg: dict) -> int:
    return int(min(cfg["max_t"], max(cfg["min_t"], cfg["work"] // num_envs)))


def bench(name: str, num_envs: int, cfg: dict) -> dict:
    """Our env with auto-reset and its raw step, interleaved call by call."""
    steps = steps_for(num_envs, cfg)
    reset, step, sample, n_agents = ours(name)
    auto = Runner(reset, step, sample, num_envs, steps)
    raw = Runner(*ours(name, auto_reset=False)[:3], num_envs, steps)
    for _ in range(cfg["repeats"]):
        auto.time_once()
        raw.time_once()
    a, r = auto.result(), raw.result()
    return {
        "env": name,
        "num_envs": num_envs,
        "steps": steps,
        "n_agents": n_agents,
        **a,
        "raw_step": r,
        "auto_reset_cost": r["steps_per_s"] / a["steps_per_s"] - 1.0,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes and fewer steps (< 1 min)")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help=f"JSON output (default {DEFAULT_OUT})")
    ap.add_argument(
        "--no-jaxmarl",
        action="store_true",
        help="leave out env=jaxmarl and the JaxMARL comparison "
        "even when jaxmarl is installed (its envs take minutes to compile)",
    )
    args = ap.parse_args(argv)
    cfg = QUICK if args.quick else FULL
    info = machine()
    print_machine(info)
    print(
        f"mode: {'quick' if args.quick else 'full'}; sizes {list(cfg['sizes'])}; median of "
        f"{cfg['repeats']} calls; one env step = every agent of one env acting once",
        flush=True,
    )

    envs = tuple(n for n in benchmark_envs() if not (args.no_jaxmarl and n == "jaxmarl"))
    results = []
    for name in envs:
        for n in cfg["sizes"]:
            results.append(bench(name, n, cfg))
            r = results[-1]
            print(
                f"  {name} N={n}: {rate(r['steps_per_s'])} steps/s, raw step "
                f"{rate(r['raw_step']['steps_per_s'])} (compile {r['compile_s']:.2f}s)",
                flush=True,
            )
    rows = [
        [
            r["env"],
            r["num_envs"],
            r["steps"],
            rate(r["steps_per_s"]),
            rate(r["steps_per_s"] * r["n_agents"]),
            rate(r["raw_step"]["steps_per_s"]),
            f"{100 * r['auto_reset_cost']:+.0f} %",
            f"{r['median_call_s'] * 1e3:.1f}",
            f"{r['compile_s']:.2f}",
        ]
        for r in results
    ]
    print(
        "\nenv throughput with auto-reset (env steps/s; agent steps/s = env steps/s x agents), and "
        "the raw step without it"
    )
    print(
        table(
            [
                "env",
                "N envs",
                "T",
                "env steps/s",
                "agent steps/s",
                "raw step/s",
                "reset cost",
                "call ms",
                "compile s",
            ],
            rows,
        )
    )

    comparison = {"available": False}
    try:
        import jaxmarl  # noqa: F401
    except ImportError:
        print(
            '\njaxmarl is not installed (pip install -e ".[bench]"): skipping the JaxMARL '
            "comparison"
        )
        comparison["reason"] = "jaxmarl not installed"
    else:
        if args.no_jaxmarl:
            print("\nJaxMARL comparison skipped (--no-jaxmarl)")
            comparison["reason"] = "skipped (--no-jaxmarl)"
    if comparison.get("reason") is None:
        comparison = {
            "available": True,
            "version": getattr(jaxmarl, "__version__", "unknown"),
            "pairs": [],
        }
        for ours_name, their_name in THEIRS.items():
            for n in cfg["sizes"]:
                steps = steps_for(n, cfg)
                a = Runner(*ours(ours_name)[:3], n, steps)
                a1 = Runner(*ours(ours_name, noise=1.0)[:3], n, steps)
                b = Runner(*theirs(their_name)[:3], n, steps)
                for _ in range(cfg["repeats"]):  # interleaved, so all see the same machine load
                    a.time_once()
                    a1.time_once()
                    b.time_once()
                ra, ra1, rb = a.result(), a1.result(), b.result()
                comparison["pairs"].append(
                    {
                        "ours": ours_name,
                        "theirs": their_name,
                        "num_envs": n,
                        "steps": steps,
                        "ours_result": ra,
                        "ours_noise1_result": ra1,
                        "theirs_result": rb,
                        "ratio_ours_over_theirs": ra["steps_per_s"] / rb["steps_per_s"],
                        "ratio_ours_noise1_over_theirs": ra1["steps_per_s"] / rb["steps_per_s"],
                    }
                )
        print(
            "\nours vs JaxMARL (interleaved). The dynamics differ: JaxMARL follows PettingZoo's "
            "continuous physics;\nours are discrete moves (scripted prey), so this compares "
            "implementations, not equal work."
        )
        print(
            table(
                [
                    "ours",
                    "theirs",
                    "N envs",
                    "ours steps/s",
                    "ours noise 1",
                    "theirs steps/s",
                    "ours/theirs",
                    "noise 1/theirs",
                ],
                [
                    [
                        p["ours"],
                        p["theirs"],
                        p["num_envs"],
                        rate(p["ours_result"]["steps_per_s"]),
                        rate(p["ours_noise1_result"]["steps_per_s"]),
                        rate(p["theirs_result"]["steps_per_s"]),
                        f"{p['ratio_ours_over_theirs']:.2f}",
                        f"{p['ratio_ours_noise1_over_theirs']:.2f}",
                    ]
                    for p in comparison["pairs"]
                ],
            )
        )

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "benchmark": "env_throughput",
                "quick": args.quick,
                "machine": info,
                "config": {**cfg, "sizes": list(cfg["sizes"]), "envs": list(envs)},
                "results": results,
                "jaxmarl": comparison,
            },
            indent=2,
        )
        + "\n"
    )
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
