"""What the extra processes of a multi-process job cost: one sweep trained as 1 process on 2 cores
against 2 processes on 1 core each (``pse_jax.distributed``), on this machine.

Four ways of training the same sweep (wildlife, ``env.noise=0,3``, 4 seeds: 8 runs in one
compiled group, the default MAPPO with adaptive PSE, a short budget), each a fresh
``python -m pse_jax.sweep`` command pinned to the cores it may use (``os.sched_setaffinity``):

  * ``1 process, 1 device``: today's default, both cores, XLA's own threads;
  * ``1 process, 2 devices``: the run axis split over 2 forced host devices (``pse_jax.sharding``);
  * ``2 processes x 1 device``: a job of 2 (``dist.*`` options, a coordinator on localhost), each
    process pinned to its own core;
  * ``1 process, 1 device, 1 core``: every run on one core, the yardstick for what a second
    process (with a core of its own, as on a second host) adds.

Per way: the command's wall time (the slowest process), and from the sweep's ``summary.json`` the
compile and the training seconds and env steps per second. The ways run interleaved, ``--rounds``
times, and each figure is the median over rounds. The persistent compilation cache is off, so
every command compiles.

    python benchmarks/processes.py [--quick] [--rounds N] [--out benchmarks/results/processes.json]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, print_machine, table  # noqa: E402

SWEEP = [
    "env=wildlife",
    "env.noise=0,3",
    "seeds=4",
    "progress=false",
    "checkpoint_every=600",
    "compile_cache=false",
]
WAYS = (
    "1 process, 1 device",
    "1 process, 2 devices",
    "2 processes x 1 device",
    "1 process, 1 device, 1 core",
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def command_env(devices: int) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    return env


def run_way(way: str, total_steps: int, folder: Path) -> dict:
    """Train the sweep one way into ``folder``; ``-> its timings``."""
    cores = sorted(os.sched_getaffinity(0))[:2]
    args = [sys.executable, "-m", "pse_jax.sweep", *SWEEP, f"total_steps={total_steps}"]
    args.append(f"out={folder}")
    if way == WAYS[2]:
        port = free_port()
        jobs = [
            (
                [
                    *args,
                    f"dist.coordinator=127.0.0.1:{port}",
                    "dist.num_processes=2",
                    f"dist.process_id={i}",
                ],
                {cores[i % len(cores)]},
                1,
            )
            for i in range(2)
        ]
    elif way == WAYS[3]:
        jobs = [(args, {cores[0]}, 1)]
    else:
        jobs = [(args, set(cores), 1 if way == WAYS[0] else 2)]
    start = time.perf_counter()
    procs = []
    for argv, pinned, devices in jobs:
        procs.append(
            subprocess.Popen(
                argv,
                env=command_env(devices),
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                preexec_fn=lambda pinned=pinned: os.sched_setaffinity(0, pinned),
            )
        )
    outputs = [p.communicate()[0] for p in procs]
    wall = time.perf_counter() - start
    if any(p.returncode for p in procs):
        raise SystemExit(f"{way} failed:\n" + "\n".join(o[-2000:] for o in outputs))
    summary = json.loads(next((folder / "cells").glob("*/summary.json")).read_text())
    return {
        "wall_s": wall,
        "compile_s": summary["compile_time_s"],
        "train_s": summary["train_time_s"],
        "env_steps_per_s": summary["env_steps_per_s"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="a shorter budget, one round")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--out", default="benchmarks/results/processes.json")
    args = parser.parse_args()
    total_steps = 9600 if args.quick else 48000
    rounds = 1 if args.quick else args.rounds
    m = machine()
    print_machine(m)
    times = {way: [] for way in WAYS}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            for i, way in enumerate(WAYS):
                t = run_way(way, total_steps, Path(tmp) / f"r{r}-w{i}")
                times[way].append(t)
                print(f"round {r + 1}/{rounds} {way}: {t}", flush=True)
    median = {
        way: {k: statistics.median(t[k] for t in runs) for k in runs[0]}
        for way, runs in times.items()
    }
    base = median[WAYS[0]]
    rows = [
        [
            way,
            f"{v['wall_s']:.1f}",
            f"{v['compile_s']:.1f}",
            f"{v['train_s']:.1f}",
            f"{v['env_steps_per_s']:,.0f}",
            f"{v['train_s'] / base['train_s']:.2f}x",
        ]
        for way, v in median.items()
    ]
    print(
        table(
            ["way", "wall s", "compile s", "train s", "env steps/s", "train time vs 1 process"],
            rows,
        )
    )
    record = {
        "benchmark": "processes",
        "quick": args.quick,
        "what": "one sweep (wildlife env.noise=0,3, 4 seeds, default MAPPO + adaptive PSE) "
        "trained four ways on this machine's 2 cores; medians over rounds",
        "command": "python benchmarks/processes.py" + (" --quick" if args.quick else ""),
        "sweep": [*SWEEP, f"total_steps={total_steps}"],
        "rounds": rounds,
        "machine": m,
        "median": median,
        "runs": times,
    }
    Path(args.out).write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
