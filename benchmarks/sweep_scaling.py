"""Sweep scaling: many MAPPO runs in one compiled ``jit(vmap(train))`` call
versus one after another.

What is timed (wildlife, a small MAPPO config, plain MAPPO ``pse=none`` unless ``--mode``; ``none``
keeps ``--quick`` within a minute of compiling on 2 CPU cores, ``pse`` compiles ~1.4x longer):
  * seeds: ``S`` seeds trained by one call of ``jit(vmap(make_train(cfg, env)))`` on ``S`` keys,
    against the same ``S`` keys run one after another through one compiled single-seed function;
  * noise levels: a sweep over ``L`` wildlife noise levels as a ``vmap`` axis (one call, same
    key for every level), against the levels run one after another.
Compilation (``.lower(...).compile()``) is timed on its own and counted in neither. Each figure is
the median over ``repeats`` rounds; in a round the vmapped call and the sequential loop run back to
back (interleaved, so both see the same machine load), every call until ``block_until_ready``.
With several devices the vmapped inputs are sharded over them (``pse_jax.sharding``); the
sequential loop always runs on one device.

The single-seed function is ``train_p(key, env_params) = make_train(cfg, env, env_params)(key)``
with the params as a *traced* argument: ``make_learner`` only uses them inside ``init`` (the
initial resets and, with adaptive PSE, the first measurement) and stores them in
``LearnerState.env_params``, which the rollout steps with, so calling it under ``vmap`` over
stacked params (``envs.core.stack_params``) sweeps the dynamics end to end. This is checked: the
noise-0 run equals the concrete-params seed run, noise 0 and noise 9 differ, and (full mode) the
noise-9 run equals ``make_train`` built with concrete noise-9 params. (Vmapping ``init`` over keys
and then replacing ``env_params`` in the state would leave the initial resets on the default params:
the same for wildlife, whose reset ignores the noise, but not in general.)

    python benchmarks/sweep_scaling.py [--quick] [--out PATH] [--mode none|da|pse]

``--cli`` times the sweep command's own path instead (``pse_jax.sweep.make_plan`` and
``pse_jax.fit.fit``, checkpoints and CSVs included): one compiled group of 4 wildlife noise
levels x 8 seeds (default MAPPO, ``pse=none``, a short budget) against the same 32 runs as 32
single-seed ``fit`` calls one after another, which is what 32 ``python -m pse_jax.train`` commands
do (each compiles), less process start-up. Each side runs in a fresh subprocess, so its peak
resident memory (``ru_maxrss``) is its own. Wall time includes compilation; compile and train
time are also given apart.

    python benchmarks/sweep_scaling.py --cli [--quick] [--out PATH]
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
import numpy as np
from _common import machine, print_machine, table  # benchmarks/ is on sys.path when run as a script

from envs import core
from envs.wildlife import make_params
from pse_jax.pse import PSEConfig
from pse_jax.sharding import can_shard, shard_seeds
from train import make_train
from train.mappo import MAPPOConfig

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "sweep_scaling.json"
DEFAULT_CLI_OUT = HERE / "results" / "sweep_cli.json"
CLI = dict(levels=(0, 3, 6, 9), seeds=8, total_steps=16_000)
CLI_QUICK = dict(levels=(0, 9), seeds=2, total_steps=3_200)

SMALL = dict(num_envs=4, rollout_len=25, update_epochs=1, num_minibatches=1, hidden=(16, 16))
FULL = dict(
    seeds=(1, 4, 16, 64), noise_points=(2, 10), total_steps=2000, repeats=3, verify_concrete=True
)
QUICK = dict(seeds=(4,), noise_points=(2,), total_steps=200, repeats=3, verify_concrete=False)
TOL = dict(rtol=1e-4, atol=1e-5)


def compile_timed(fn, *args):
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t


def timed(thunk) -> float:
    t = time.perf_counter()
    jax.block_until_ready(thunk())
    return time.perf_counter() - t


def max_diff(a, b) -> float:
    """Largest absolute difference over all leaves (NaN in both counts as equal, in one as inf)."""
    worst = 0.0
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        d = np.where(np.isnan(x) & np.isnan(y), 0.0, np.abs(x - y))
        worst = max(worst, float(np.max(np.nan_to_num(d, nan=np.inf), initial=0.0)))
    return worst


def close(a, b) -> bool:
    return all(
        np.allclose(np.asarray(x), np.asarray(y), equal_nan=True, **TOL)
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b))
    )


def row_of(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def outcome(out):
    """What a run produced, for comparisons: final params and the per-update metrics."""
    state, metrics = out
    return {"params": state.train.params, "metrics": metrics}


def place(tree, n):
    return shard_seeds(tree) if jax.device_count() > 1 and can_shard(n) else tree


# ----------------------------------------------------------------------------------------------
# Benchmark
# ----------------------------------------------------------------------------------------------


def compare(label, n, batched, single_args, repeats):
    """Interleaved rounds of one vmapped call against ``n`` sequential single calls."""
    vmapped, args = batched
    single, per_item_args = single_args
    jax.block_until_ready((vmapped(*args), single(*per_item_args[0])))  # warm-up, not counted
    vm_t, seq_t = [], []
    for _ in range(repeats):
        vm_t.append(timed(lambda: vmapped(*args)))
        seq_t.append(sum(timed(lambda a=a: single(*a)) for a in per_item_args))
    vm, seq = statistics.median(vm_t), statistics.median(seq_t)
    return {
        "axis": label,
        "n": n,
        "vmap_s": vm,
        "sequential_s": seq,
        "vmap_per_item_s": vm / n,
        "sequential_per_item_s": seq / n,
        "speedup_sequential_over_vmap": seq / vm,
        "vmap_rounds_s": vm_t,
        "sequential_rounds_s": seq_t,
    }


# ----------------------------------------------------------------------------------------------
# The sweep command's own path
# ----------------------------------------------------------------------------------------------


def cli_part(part: str, opt: dict) -> dict:
    """One side of ``--cli``, in this (fresh) process: ``group`` or ``sequential``."""
    import io
    import resource
    import tempfile

    from pse_jax.fit import fit
    from pse_jax.sweep import make_plan

    base = [
        "env=wildlife",
        "pse=none",
        f"total_steps={opt['total_steps']}",
        "progress=false",
        "compile_cache=false",
    ]
    levels = ",".join(str(x) for x in opt["levels"])
    sink = io.StringIO()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t = time.perf_counter()
        if part == "group":
            plan = make_plan(base + [f"env.noise={levels}", f"seeds={opt['seeds']}"]).at(root)
            assert len(plan.groups) == 1
            summaries = fit(plan.cells, root / "g0", False, sink)
            compile_s, train_s = summaries[0]["compile_time_s"], summaries[0]["train_time_s"]
            runs = len(plan.cells) * opt["seeds"]
        else:
            compile_s = train_s = 0.0
            runs = 0
            for level in opt["levels"]:
                for seed in range(opt["seeds"]):
                    plan = make_plan(base + [f"env.noise={level}", "seeds=1", f"seed={seed}"]).at(
                        root / f"{level}-{seed}"
                    )
                    (summary,) = fit(plan.cells, root / f"{level}-{seed}", False, sink)
                    compile_s += summary["compile_time_s"]
                    train_s += summary["train_time_s"]
                    runs += 1
        wall = time.perf_counter() - t
    return {
        "part": part,
        "runs": runs,
        "wall_s": wall,
        "compile_s": compile_s,
        "train_s": train_s,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def cli_main(args) -> int:
    import subprocess

    opt = CLI_QUICK if args.quick else CLI
    info = machine()
    print_machine(info)
    print(
        f"sweep CLI path: wildlife MAPPO pse=none, levels {opt['levels']} x {opt['seeds']} seeds, "
        f"{opt['total_steps']} env steps per run; each side in a fresh subprocess",
        flush=True,
    )
    parts = {}
    for part in ("group", "sequential"):
        proc = subprocess.run(
            [sys.executable, __file__, "--cli-part", part] + (["--quick"] if args.quick else []),
            capture_output=True,
            text=True,
            check=False,
        )
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            return 1
        parts[part] = json.loads(proc.stdout.strip().splitlines()[-1])
        p = parts[part]
        print(
            f"  {part}: {p['runs']} runs, wall {p['wall_s']:.1f}s (compile {p['compile_s']:.1f}s, "
            f"train {p['train_s']:.1f}s), peak RSS {p['peak_rss_mib']:.0f} MiB",
            flush=True,
        )
    g, s = parts["group"], parts["sequential"]
    ratios = {
        "wall_sequential_over_group": s["wall_s"] / g["wall_s"],
        "train_sequential_over_group": s["train_s"] / g["train_s"],
        "peak_rss_group_over_sequential": g["peak_rss_mib"] / s["peak_rss_mib"],
    }
    print("ratios: " + ", ".join(f"{k}={v:.2f}" for k, v in ratios.items()))
    out_path = Path(args.out or DEFAULT_CLI_OUT)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(
        json.dumps(
            {
                "benchmark": "sweep_cli",
                "quick": args.quick,
                "machine": info,
                "config": {"env": "wildlife", "alg": "mappo", "pse": "none", **opt},
                "parts": parts,
                "ratios": ratios,
            },
            indent=2,
            default=list,
        )
        + "\n"
    )
    print(f"wrote {out_path}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--quick", action="store_true", help="4 seeds, noise 0 and 9, a tiny budget (< 1 min)"
    )
    ap.add_argument(
        "--out",
        default=None,
        help=f"JSON output (default {DEFAULT_OUT}; with --cli {DEFAULT_CLI_OUT})",
    )
    ap.add_argument(
        "--mode", default="none", choices=("none", "da", "pse"), help="PSE mode (default none)"
    )
    ap.add_argument(
        "--cli", action="store_true", help="time the sweep command's own path (see the docstring)"
    )
    ap.add_argument("--cli-part", choices=("group", "sequential"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.cli_part:
        print(json.dumps(cli_part(args.cli_part, CLI_QUICK if args.quick else CLI)))
        return 0
    if args.cli:
        return cli_main(args)
    opt = QUICK if args.quick else FULL
    info = machine()
    print_machine(info)

    env = core.make("wildlife")
    cfg = MAPPOConfig(
        total_steps=opt["total_steps"], pse=PSEConfig(mode=args.mode, weight=0.1), **SMALL
    )
    print(
        f"mode: {'quick' if args.quick else 'full'}; wildlife, MAPPO pse={args.mode}, "
        f"{cfg.num_updates} updates x {cfg.steps_per_update} env steps per run; median of "
        f"{opt['repeats']} interleaved rounds; compile not counted",
        flush=True,
    )

    def train_p(key, env_params):
        return make_train(cfg, env, env_params)(key)

    default = env.default_params()
    key0 = jax.random.PRNGKey(0)
    compile_s = {}
    single, compile_s["single"] = compile_timed(train_p, key0, default)

    # ---------------------------------------------------------------- seeds
    train = make_train(cfg, env)
    results, seed_out = [], None
    for n in opt["seeds"]:
        keys = jax.random.split(key0, n)
        vk = place(keys, n)
        vmapped, compile_s[f"vmap_seeds_{n}"] = compile_timed(jax.vmap(train), vk)
        r = compare(
            "seeds", n, (vmapped, (vk,)), (single, [(k, default) for k in keys]), opt["repeats"]
        )
        out_v, out_s = outcome(vmapped(vk)), outcome(single(keys[n - 1], default))
        r["last_seed_max_abs_diff"] = max_diff(row_of(out_v, n - 1), out_s)
        r["last_seed_agrees"] = close(row_of(out_v, n - 1), out_s)
        r["compile_s"] = compile_s[f"vmap_seeds_{n}"]
        results.append(r)
        seed_out = out_v
        print(
            f"  seeds={n}: vmap {r['vmap_s']:.3f}s, sequential {r['sequential_s']:.3f}s", flush=True
        )

    # ---------------------------------------------------------------- noise levels
    # the noise sweep uses the first key of the last seed sweep, so its level-0 run can be checked
    # against that seed's run through make_train's concrete (default, noise 0) params
    sweep_key = jax.random.split(key0, opt["seeds"][-1])[0]
    checks = {}
    for n in opt["noise_points"]:
        levels = [round(x) for x in np.linspace(0, 9, n)]
        stacked = core.stack_params([make_params(level) for level in levels])
        keys = jnp.broadcast_to(sweep_key, (n,) + sweep_key.shape)
        vk, vp = place(keys, n), place(stacked, n)
        vmapped, compile_s[f"vmap_noise_{n}"] = compile_timed(jax.vmap(train_p), vk, vp)
        r = compare(
            "noise",
            n,
            (vmapped, (vk, vp)),
            (single, [(sweep_key, make_params(lv)) for lv in levels]),
            opt["repeats"],
        )
        r["levels"] = levels
        r["compile_s"] = compile_s[f"vmap_noise_{n}"]
        out = outcome(vmapped(vk, vp))
        first, last = row_of(out, 0), row_of(out, n - 1)
        # noise 0 through traced, vmapped params == seed 0 through make_train's concrete params
        checks[f"noise{n}_level0_equals_concrete_seed_run"] = close(first, row_of(seed_out, 0))
        checks[f"noise{n}_level0_max_abs_diff"] = max_diff(first, row_of(seed_out, 0))
        checks[f"noise{n}_level0_vs_level9_params_max_abs_diff"] = max_diff(
            first["params"], last["params"]
        )
        checks[f"noise{n}_level0_differs_from_level9"] = not close(first, last)
        results.append(r)
        print(
            f"  noise levels={levels}: vmap {r['vmap_s']:.3f}s, sequential "
            f"{r['sequential_s']:.3f}s",
            flush=True,
        )
    if opt["verify_concrete"]:
        env9 = core.make("wildlife", noise=9)
        concrete9 = outcome(jax.jit(make_train(cfg, env9))(sweep_key))
        checks["level9_equals_concrete_noise9_make_train"] = close(last, concrete9)
        checks["level9_concrete_max_abs_diff"] = max_diff(last, concrete9)

    rows = [
        [
            r["axis"],
            r["n"],
            f"{r['vmap_s']:.3f}",
            f"{r['sequential_s']:.3f}",
            f"{r['vmap_per_item_s'] * 1e3:.1f}",
            f"{r['sequential_per_item_s'] * 1e3:.1f}",
            f"{r['speedup_sequential_over_vmap']:.2f}x",
            f"{r['compile_s']:.1f}",
        ]
        for r in results
    ]
    print(
        f"\nsweep scaling (compile of the single-run function: {compile_s['single']:.1f}s, not "
        "counted)"
    )
    print(
        table(
            [
                "axis",
                "n",
                "vmap s",
                "sequential s",
                "vmap ms/run",
                "seq ms/run",
                "seq/vmap",
                "vmap compile s",
            ],
            rows,
        )
    )
    print(
        "checks: "
        + ", ".join(
            f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in checks.items()
        )
    )

    out_path = Path(args.out or DEFAULT_OUT)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(
        json.dumps(
            {
                "benchmark": "sweep_scaling",
                "quick": args.quick,
                "machine": info,
                "config": {
                    "env": "wildlife",
                    "pse_mode": args.mode,
                    "num_updates": cfg.num_updates,
                    "steps_per_update": cfg.steps_per_update,
                    **{k: v for k, v in opt.items()},
                    **SMALL,
                },
                "results": results,
                "compile_s": compile_s,
                "checks": checks,
            },
            indent=2,
            default=list,
        )
        + "\n"
    )
    print(f"\nwrote {out_path}")
    ok = all(v for k, v in checks.items() if k.endswith("differs_from_level9"))
    if not ok:
        print(
            "error: the noise sweep did not change the result: swept params do not reach the "
            "dynamics",
            file=sys.stderr,
        )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
