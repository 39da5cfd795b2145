"""Training throughput: MAPPO env steps/s with ``pse=none``, ``da`` and ``pse``, PSE cost
vs group size, FLOP/s.

What is timed: one compiled ``learner.update`` (``train/mappo.py``): a rollout of
``num_envs x rollout_len`` env steps, GAE and ``update_epochs x num_minibatches`` gradient steps.
Env steps/s = ``steps_per_update`` / median time per update.

1. Every registered env, with ``pse=none``, ``da``, ``pse`` (the env's default group) and
   ``pse-transformed`` (``pse.ratio=transformed``: the behaviour policy also runs on the |G|
   transformed observation streams in the rollout, which eq. 5's ratio does not need for a
   feed-forward policy), and the ratio of each to ``none``; ``pse-transformed`` over ``pse`` is
   what eq. 5 saves.
2. PSE cost vs group size on ``cooperative_navigation``: ``pse=pse`` with the groups trivial, c2,
   c4, d4 (1, 2, 4, 8 elements), each next to plain MAPPO (``pse=none``) on a batch |G| times
   larger (``num_envs * |G|``). Full augmentation multiplies the data of the gradient steps by
   |G|, so ``none`` on a |G|-times batch is the yardstick; the ratio pse / (|G|-batch none) is the
   cost of the extra work PSE does (behaviour streams in the rollout, consistency loss). The
   training time at equal env steps is time per update / steps_per_update (the |G|-batch run
   collects |G| times the env steps per update).
3. Achieved FLOP/s: ``compiled.cost_analysis()["flops"]`` / time per update, as a fraction of this
   CPU's float32 matmul FLOP/s (a jitted ``jnp.dot`` of two n x n matrices, 2 n^3 flops, median of
   repeats). XLA's cost analysis counts the body of a loop (``lax.scan``) once, not once per
   iteration, so the raw count misses most of the work; a loop-corrected estimate is printed
   next to it: from the counts (of the lowered module) with ``num_minibatches`` m and 2m,
   count(m) = R + G/m, where G is one pass of gradient steps over all data and R the rest
   (rollout step and GAE step, counted once each), and executed ~ rollout_len * R +
   update_epochs * G.

How: every config is built and its update compiled once
(``jax.jit(learner.update).lower(state).compile()``, timed on its own, shared between sections
when the config is the same), run once as a warm-up, then all configs are timed interleaved, one
update each per round, for ``repeats`` rounds on the same input state (``block_until_ready``), so
that all see the same machine load; the median is reported.

    python benchmarks/train_throughput.py [--quick] [--out PATH]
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

from envs.core import make
from pse_jax.pse import PSEConfig
from train.mappo import MAPPOConfig, make_learner

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "train_throughput.json"
SCALING_ENV = "cooperative_navigation"

FULL = dict(
    envs=None,
    modes=("none", "da", "pse", "pse-transformed"),
    group=None,
    groups=("trivial", "c2", "c4", "d4"),
    num_envs=16,
    rollout_len=50,
    update_epochs=2,
    num_minibatches=2,
    repeats=5,
    matmul_n=1024,
)
QUICK = dict(
    envs=(SCALING_ENV,),
    modes=("none", "pse", "pse-transformed"),
    group="c4",
    groups=("trivial", "c4"),
    num_envs=4,
    rollout_len=10,
    update_epochs=1,
    num_minibatches=2,
    repeats=5,
    matmul_n=512,
)


def pse_config(mode: str, group) -> PSEConfig:
    """``none``, ``da``, ``pse`` or ``pse-transformed`` (the ratio ablation); ``pse`` at the
    supplement's fixed weight, so that an update is timed without the adaptive measurement."""
    base, _, ratio = mode.partition("-")
    if ratio:  # the ablation's denominator reads every element's behaviour stream
        return PSEConfig(mode=base, group=group, ratio=ratio, weight=0.1, images="all")
    return PSEConfig(mode=base, group=group, weight=0.1)


def rate(x: float) -> str:
    return f"{x / 1e6:.2f}M" if x >= 1e6 else f"{x / 1e3:.1f}k"


def flops_of(cost) -> float:
    """``flops`` of a ``cost_analysis()`` result: a dict, or a list of dicts (older jax)."""
    if cost is None:
        return float("nan")
    if isinstance(cost, dict):
        cost = [cost]
    return float(sum(c.get("flops", 0.0) for c in cost))


class Bench:
    """One MAPPO config: its compiled update and input state, ready to time."""

    def __init__(
        self, env_name: str, mode: str, group: str | None, num_envs: int, cfg: dict, seed: int = 0
    ):
        env = make(env_name)
        group = (group or env.group_name) if mode != "none" else None
        self.env, self.mode, self.group, self.num_envs = env_name, mode, group, num_envs
        self.group_size = env.group(group).size if group else 1

        def mappo(num_minibatches):
            return MAPPOConfig(
                num_envs=num_envs,
                rollout_len=cfg["rollout_len"],
                update_epochs=cfg["update_epochs"],
                num_minibatches=num_minibatches,
                pse=pse_config(mode, group),
            )

        self.mcfg = mappo(cfg["num_minibatches"])
        learner = make_learner(self.mcfg, env)
        self.state = jax.block_until_ready(jax.jit(learner.init)(jax.random.PRNGKey(seed)))
        t = time.perf_counter()
        self.compiled = jax.jit(learner.update).lower(self.state).compile()
        self.compile_s = time.perf_counter() - t
        self.flops_raw = flops_of(self.compiled.cost_analysis())
        # loop correction from the lowered (uncompiled, cheap) modules with m and 2m minibatches
        m = cfg["num_minibatches"]
        c1 = flops_of(jax.jit(learner.update).lower(self.state).cost_analysis())
        c2 = flops_of(
            jax.jit(make_learner(mappo(2 * m), env).update).lower(self.state).cost_analysis()
        )
        grad_pass = 2 * m * (c1 - c2)
        rest = c1 - grad_pass / m
        self.flops_est = cfg["rollout_len"] * rest + cfg["update_epochs"] * grad_pass
        jax.block_until_ready(self.compiled(self.state))  # warm-up, not counted
        self.times: list[float] = []

    def time_once(self) -> float:
        t = time.perf_counter()
        jax.block_until_ready(self.compiled(self.state))
        self.times.append(time.perf_counter() - t)
        return self.times[-1]

    @property
    def update_s(self) -> float:
        return statistics.median(self.times)

    def result(self) -> dict:
        return {
            "env": self.env,
            "mode": self.mode,
            "group": self.group,
            "group_size": self.group_size,
            "num_envs": self.num_envs,
            "steps_per_update": self.mcfg.steps_per_update,
            "update_s": self.update_s,
            "steps_per_s": self.mcfg.steps_per_update / self.update_s,
            "s_per_env_step": self.update_s / self.mcfg.steps_per_update,
            "compile_s": self.compile_s,
            "flops_cost_analysis": self.flops_raw,
            "flops_loop_corrected": self.flops_est,
            "update_call_s": self.times,
        }


def matmul_flops_per_s(n: int, repeats: int) -> dict:
    a = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(2), (n, n), jnp.float32)
    f = jax.jit(jnp.dot).lower(a, b).compile()
    jax.block_until_ready(f(a, b))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(a, b))
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    return {"n": n, "median_s": med, "flops_per_s": 2 * n**3 / med, "call_s": times}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--quick", action="store_true", help="one env, no da, two groups, a tiny config (< 1 min)"
    )
    ap.add_argument("--out", default=str(DEFAULT_OUT), help=f"JSON output (default {DEFAULT_OUT})")
    args = ap.parse_args(argv)
    cfg = dict(QUICK if args.quick else FULL)
    cfg["envs"] = tuple(cfg["envs"] or benchmark_envs())
    info = machine()
    print_machine(info)
    print(
        f"mode: {'quick' if args.quick else 'full'}; MAPPO num_envs={cfg['num_envs']} "
        f"rollout_len={cfg['rollout_len']} update_epochs={cfg['update_epochs']} "
        f"num_minibatches={cfg['num_minibatches']}; median of {cfg['repeats']} interleaved updates",
        flush=True,
    )

    benches: dict[tuple, Bench] = {}

    def bench(env_name, mode, group, num_envs):
        key = (
            env_name,
            mode,
            (group or make(env_name).group_name) if mode != "none" else None,
            num_envs,
        )
        if key not in benches:
            benches[key] = b = Bench(env_name, mode, group, num_envs, cfg)
            print(
                f"  compiled {env_name} pse={mode} group={b.group} N={num_envs}: "
                f"{b.compile_s:.2f}s",
                flush=True,
            )
        return benches[key]

    t0 = time.perf_counter()
    training = [
        [bench(e, m, cfg["group"], cfg["num_envs"]) for m in cfg["modes"]] for e in cfg["envs"]
    ]
    scaling = []
    for g in cfg["groups"]:
        p = bench(SCALING_ENV, "pse", g, cfg["num_envs"])
        scaling.append((p, bench(SCALING_ENV, "none", None, cfg["num_envs"] * p.group_size)))
    compile_total = time.perf_counter() - t0
    mm = matmul_flops_per_s(cfg["matmul_n"], 3)  # warm
    t1 = time.perf_counter()
    for _ in range(cfg["repeats"]):  # interleaved, so every config sees the same machine load
        for b in benches.values():
            b.time_once()
    mm_times = matmul_flops_per_s(cfg["matmul_n"], 10 * cfg["repeats"])
    mm = {**mm_times, "warmup_flops_per_s": mm["flops_per_s"]}
    time_total = time.perf_counter() - t1

    train_rows = []
    for row in training:
        base = row[0] if row[0].mode == "none" else None
        for b in row:
            train_rows.append(
                {
                    **{k: v for k, v in b.result().items() if k != "update_call_s"},
                    "ratio_to_none": base.update_s / b.update_s if base else None,
                }
            )
    print(
        "\n1. training throughput (env steps/s of one MAPPO update; ratio = steps/s over "
        "pse=none's)"
    )
    print(
        table(
            ["env", "pse", "group", "env steps/s", "update ms", "ratio to none", "compile s"],
            [
                [
                    r["env"],
                    r["mode"],
                    r["group"] or "-",
                    rate(r["steps_per_s"]),
                    f"{r['update_s'] * 1e3:.1f}",
                    "-" if r["ratio_to_none"] is None else f"{r['ratio_to_none']:.2f}",
                    f"{r['compile_s']:.2f}",
                ]
                for r in train_rows
            ],
        )
    )

    scale_rows = []
    for p, n in scaling:
        scale_rows.append(
            {
                "group": p.group,
                "group_size": p.group_size,
                "pse_num_envs": p.num_envs,
                "none_num_envs": n.num_envs,
                "pse_update_s": p.update_s,
                "none_update_s": n.update_s,
                "ratio_pse_over_none": p.update_s / n.update_s,
                "pse_s_per_env_step": p.update_s / p.mcfg.steps_per_update,
                "none_s_per_env_step": n.update_s / n.mcfg.steps_per_update,
                "pse_compile_s": p.compile_s,
                "none_compile_s": n.compile_s,
            }
        )
    print(
        f"\n2. PSE cost vs group size on {SCALING_ENV}: pse=pse at N={cfg['num_envs']} next to "
        "pse=none at N x |G| (same gradient-step data);\n   us/env step = training time per env "
        "step (time per update / steps per update)"
    )
    print(
        table(
            [
                "group",
                "|G|",
                "pse update ms",
                "none N",
                "none update ms",
                "pse/none",
                "pse us/env step",
                "none us/env step",
            ],
            [
                [
                    r["group"],
                    r["group_size"],
                    f"{r['pse_update_s'] * 1e3:.1f}",
                    r["none_num_envs"],
                    f"{r['none_update_s'] * 1e3:.1f}",
                    f"{r['ratio_pse_over_none']:.2f}",
                    f"{r['pse_s_per_env_step'] * 1e6:.1f}",
                    f"{r['none_s_per_env_step'] * 1e6:.1f}",
                ]
                for r in scale_rows
            ],
        )
    )

    peak = mm["flops_per_s"]
    flop_rows = [
        {
            "env": b.env,
            "mode": b.mode,
            "group": b.group,
            "num_envs": b.num_envs,
            "flops_cost_analysis": b.flops_raw,
            "flops_loop_corrected": b.flops_est,
            "update_s": b.update_s,
            "flops_per_s": b.flops_raw / b.update_s,
            "flops_per_s_corrected": b.flops_est / b.update_s,
            "fraction_of_matmul": b.flops_raw / b.update_s / peak,
            "fraction_of_matmul_corrected": b.flops_est / b.update_s / peak,
        }
        for b in benches.values()
    ]
    print(
        f"\n3. achieved FLOP/s of one update vs float32 matmul ({mm['n']}x{mm['n']} jnp.dot: "
        f"{peak / 1e9:.1f} GFLOP/s)\n   XLA cost_analysis counts loop bodies once; 'corrected' "
        "scales them by their trip counts (estimate, see docstring)"
    )
    print(
        table(
            [
                "env",
                "pse",
                "group",
                "N",
                "MFLOP/update",
                "GFLOP/s",
                "of matmul",
                "corr. MFLOP",
                "corr. GFLOP/s",
                "corr. of matmul",
            ],
            [
                [
                    r["env"],
                    r["mode"],
                    r["group"] or "-",
                    r["num_envs"],
                    f"{r['flops_cost_analysis'] / 1e6:.1f}",
                    f"{r['flops_per_s'] / 1e9:.2f}",
                    f"{r['fraction_of_matmul']:.1%}",
                    f"{r['flops_loop_corrected'] / 1e6:.1f}",
                    f"{r['flops_per_s_corrected'] / 1e9:.2f}",
                    f"{r['fraction_of_matmul_corrected']:.1%}",
                ]
                for r in flop_rows
            ],
        )
    )
    print(f"\ncompile {compile_total:.1f}s for {len(benches)} configs; timing {time_total:.1f}s")

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "benchmark": "train_throughput",
                "quick": args.quick,
                "machine": info,
                "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.items()},
                "results": [b.result() for b in benches.values()],
                "training": train_rows,
                "group_scaling": scale_rows,
                "flops": flop_rows,
                "matmul": mm,
                "compile_total_s": compile_total,
                "timing_total_s": time_total,
            },
            indent=2,
        )
        + "\n"
    )
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
