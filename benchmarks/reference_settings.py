"""Training env steps/s at the settings of the stacks we compare against, through the CLI's loop.

Each row is ``python -m pse_jax.train`` of one command line (``train.fit``, the one training
loop: compiled chunks of ``log_every`` updates, metrics to CSV, checkpoints), run for
``--steps`` env steps per seed into a temporary folder; the number reported is the run's
``env_steps_per_s`` from its ``summary.json`` (env steps over training time, compile apart).

The settings, and the reference rates measured on this machine type (2 CPU cores) that they are
compared with, are those of the speed issue:

* the paper's PyTorch stack (marlbenchmark/on-policy, MAPPO-MLP, 25-step episodes, 10 epochs,
  1 minibatch): 1.28k env steps/s with 8 rollout threads, 1.95k with 128;
* JaxMARL 0.2.0's own baselines on ``MPE_simple_spread_v3`` (1M env steps): MAPPO-GRU 2.6k,
  IPPO-FF 37.9k, QMIX-GRU 9.3k env steps/s.

Needs ``jaxmarl`` (``pip install -e ".[bench]"``): every row trains on ``env=jaxmarl``
(``MPE_simple_spread_v3`` through our adapter). The QMIX row's command is ours (JaxMARL's 8 envs
x 26 steps, one gradient step of 32 episodes, lr 0.005, gamma 0.9); the issue did not give one.

    python benchmarks/reference_settings.py [--steps N] [--out PATH]
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import tempfile
from pathlib import Path

from _common import machine, print_machine, table  # benchmarks/ is on sys.path when run as a script

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "reference_settings.json"

JAXMARL_PPO = (
    "alg.num_envs=16 alg.rollout_len=128 alg.num_minibatches=4 alg.anneal_lr=true alg.hidden=[128] "
    "alg.activation=tanh alg.max_grad_norm=0.5 alg.vf_coef=0.5"
)
ROWS = [
    # name, overrides, reference stack, reference env steps/s, target factor over the reference
    (
        "paper MAPPO-FF, 8 envs",
        "alg.num_envs=8 alg.rollout_len=25 alg.update_epochs=10 alg.num_minibatches=1",
        "marlbenchmark/on-policy, 8 threads",
        1280.0,
        30.0,
    ),
    (
        "paper MAPPO-FF, 128 envs",
        "alg.num_envs=128 alg.rollout_len=25 alg.update_epochs=10 alg.num_minibatches=1",
        "marlbenchmark/on-policy, 128 threads",
        1950.0,
        None,
    ),
    (
        "JaxMARL MAPPO-GRU",
        f"{JAXMARL_PPO} alg.lr=2e-3 alg.recurrent=true alg.gru_features=128 alg.chunk_len=128",
        "JaxMARL MAPPO-GRU",
        2600.0,
        3.0,
    ),
    ("JaxMARL MAPPO-FF", f"{JAXMARL_PPO} alg.lr=2.5e-4", "JaxMARL IPPO-FF", 37900.0, 1.0),
    (
        "JaxMARL QMIX",
        "alg=qmix alg.num_envs=8 alg.rollout_len=26 alg.grad_steps=1 alg.batch_size=32 "
        "alg.lr=0.005 alg.gamma=0.9 alg.seq_len=26 alg.burn_in=0",
        "JaxMARL QMIX-GRU",
        9300.0,
        2.0,
    ),
]


def rate(x: float) -> str:
    return f"{x / 1e6:.2f}M" if x >= 1e6 else f"{x / 1e3:.1f}k"


def train_rate(overrides: list[str], folder: Path) -> dict:
    """One ``train`` run of ``overrides``: its summary's timings."""
    from pse_jax.experiment import build, compose
    from pse_jax.fit import Cell, fit

    exp = build(compose(overrides))
    summary = fit([Cell(exp, folder)], folder, resuming=False, out=io.StringIO())[0]
    return {
        k: summary[k]
        for k in (
            "env_steps_per_s",
            "train_time_s",
            "compile_time_s",
            "updates",
            "env_steps_per_seed",
        )
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=float, default=200_000, help="env steps per row (default 200k)")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help=f"JSON output (default {DEFAULT_OUT})")
    args = ap.parse_args(argv)
    try:
        import jaxmarl  # noqa: F401
    except ImportError:
        print(
            'jaxmarl is not installed (pip install -e ".[bench]"): these settings train on '
            "env=jaxmarl"
        )
        return 1
    info = machine()
    print_machine(info)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, extra, ref_name, ref_rate, target) in enumerate(ROWS):
            overrides = [
                "env=jaxmarl",
                "pse=none",
                "seeds=1",
                f"total_steps={int(args.steps)}",
                "progress=false",
                "compile_cache=false",  # every run compiles
                *extra.split(),
            ]
            r = train_rate(overrides, Path(tmp) / f"row{i}")
            ratio = r["env_steps_per_s"] / ref_rate
            results.append(
                {
                    "name": name,
                    "command": "python -m pse_jax.train " + " ".join(overrides),
                    "reference": ref_name,
                    "reference_steps_per_s": ref_rate,
                    "ratio": ratio,
                    "target_ratio": target,
                    "meets_target": None if target is None else ratio >= target,
                    **r,
                }
            )
            print(
                f"  {name}: {rate(r['env_steps_per_s'])} env steps/s ({ratio:.2f}x {ref_name})",
                flush=True,
            )
    print("\nours (python -m pse_jax.train, env=jaxmarl) against the reference stacks")
    print(
        table(
            ["setting", "ours steps/s", "reference", "ref steps/s", "ours/ref", "target"],
            [
                [
                    r["name"],
                    rate(r["env_steps_per_s"]),
                    r["reference"],
                    rate(r["reference_steps_per_s"]),
                    f"{r['ratio']:.2f}",
                    "-"
                    if r["target_ratio"] is None
                    else f">= {r['target_ratio']:g} ({'met' if r['meets_target'] else 'not met'})",
                ]
                for r in results
            ],
        )
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "benchmark": "reference_settings",
                "machine": info,
                "steps": args.steps,
                "results": results,
            },
            indent=2,
        )
        + "\n"
    )
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
