"""Several runs in one compiled call: all vmapped together, or one run at a time.

What is timed: the function ``pse_jax.fit.fit`` compiles (``pse_jax.chunks.chunk_program``), a
chunk of ``CHUNK`` updates for every one of a config's seeds, with the seeds vmapped together
(block = all) and with one seed at a time (block 1: a ``lax.map`` over them, one run's program
each). Both are compiled once, then called alternately ``repeats`` times on their own outputs
(``block_until_ready``); the median time per update is reported, and ``rows``, the network rows a
gradient step of one run reads (``Learner.batch_rows``), which ``pse_jax.chunks.vmap_block``
decides by. Results are the same to float rounding either way; only the speed differs.

    python benchmarks/vmap_block.py [--quick] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
from _common import machine, print_machine, table  # benchmarks/ is on sys.path when run as a script

from pse_jax.chunks import SEQUENTIAL_ROWS, chunk_program, vmap_block
from pse_jax.experiment import build, compose

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "vmap_block.json"
CHUNK = 5

PAPER = "alg.num_envs=8 alg.rollout_len=25 alg.update_epochs=10 alg.num_minibatches=1"
FULL = dict(
    repeats=6,
    configs={
        "default job (env=wildlife, pse=pse)": "env=wildlife seeds=4",
        "env=wildlife pse=da": "env=wildlife pse=da seeds=4",
        "env=wildlife pse=none": "env=wildlife pse=none seeds=4",
        "navigation pse=pse": "env=cooperative_navigation seeds=4",
        "navigation pse=none, the paper's batch (8 seeds)": (
            f"env=cooperative_navigation pse=none seeds=8 {PAPER}"
        ),
    },
)
QUICK = dict(
    repeats=2,
    configs={
        "wildlife pse=none, small": (
            "env=wildlife pse=none seeds=2 alg.num_envs=4 alg.rollout_len=20"
        )
    },
)


def bench(overrides: str, repeats: int) -> dict:
    exp = build(compose(overrides.split()))
    learner, runs = exp.learner(), exp.run.seeds
    state = jax.jit(jax.vmap(learner.init))(jax.random.split(jax.random.PRNGKey(0), runs))
    calls = {}
    for block in (runs, 1):
        t = time.perf_counter()
        compiled = jax.jit(chunk_program(learner, CHUNK, runs, block)).lower(state).compile()
        compile_s = time.perf_counter() - t
        calls[block] = [
            compiled,
            jax.block_until_ready(compiled(state)[0]),
            [],
            compile_s,
        ]  # warm-up
    for _ in range(repeats):
        for _block, entry in calls.items():
            t = time.perf_counter()
            entry[1] = jax.block_until_ready(entry[0](entry[1])[0])
            entry[2].append((time.perf_counter() - t) / CHUNK)
    per_update = {b: statistics.median(c[2]) for b, c in calls.items()}
    return {
        "overrides": overrides,
        "runs": runs,
        "rows": learner.batch_rows,
        "vmapped_ms_per_update": per_update[runs] * 1e3,
        "one_at_a_time_ms_per_update": per_update[1] * 1e3,
        "speedup_one_at_a_time": per_update[runs] / per_update[1],
        "default_block": vmap_block(None, learner, runs, False),
        "update_s": {str(b): c[2] for b, c in calls.items()},
        "compile_s": {str(b): c[3] for b, c in calls.items()},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one small config (< 1 min)")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help=f"JSON output (default {DEFAULT_OUT})")
    args = ap.parse_args(argv)
    cfg = QUICK if args.quick else FULL
    info = machine()
    print_machine(info)
    results = []
    for label, overrides in cfg["configs"].items():
        results.append({"label": label, **bench(overrides, cfg["repeats"])})
        r = results[-1]
        print(
            f"  {label}: vmapped {r['vmapped_ms_per_update']:.1f} ms, one at a time "
            f"{r['one_at_a_time_ms_per_update']:.1f} ms per update",
            flush=True,
        )
    print(
        f"\nruns vmapped together against one run at a time (median of {cfg['repeats']} "
        f"alternating calls of {CHUNK} updates); the trainer runs one at a time on the CPU when "
        f"rows >= {SEQUENTIAL_ROWS}"
    )
    print(
        table(
            ["config", "runs", "rows", "vmapped ms/update", "one at a time", "speed-up", "default"],
            [
                [
                    r["label"],
                    r["runs"],
                    r["rows"],
                    f"{r['vmapped_ms_per_update']:.1f}",
                    f"{r['one_at_a_time_ms_per_update']:.1f}",
                    f"{r['speedup_one_at_a_time']:.2f}x",
                    "one at a time" if r["default_block"] == 1 else "vmapped",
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
                "benchmark": "vmap_block",
                "quick": args.quick,
                "machine": info,
                "chunk": CHUNK,
                "sequential_rows": SEQUENTIAL_ROWS,
                "repeats": cfg["repeats"],
                "results": results,
            },
            indent=1,
        )
    )
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
