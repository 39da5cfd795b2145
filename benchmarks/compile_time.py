"""Compile time and speed of training with JAX's rolled Threefry lowering on CPU against the
unrolled one ``pse_jax`` registers (``pse_jax/threefry_cpu.py``).

Each row is one ``python -m pse_jax.train`` command (``train.fit``: compiled chunks of
``log_every`` updates) run in a fresh process, once with ``PSE_JAX_ROLLED_THREEFRY=1`` (JAX's
default: every random draw a five-round while loop) and once without, alternating, ``--repeats``
times; the medians of the run's ``compile_time_s`` and ``env_steps_per_s`` (from its
``summary.json``) are reported with their ratios. ``--parts`` instead splits the default job's
compile by what its update holds: the default (adaptive PSE), a fixed consistency weight (no
breaking measurement), naive augmentation and plain training, each with the unrolled lowering
and the default job's 4 seeds, into ``compile_parts.json``. Every run has the compilation cache
off (``compile_cache=false``), so that every run compiles. The random bits are the same either
way, so each pair of runs gives the same metrics.

    python benchmarks/compile_time.py [--repeats N] [--out PATH]
    python benchmarks/compile_time.py --parts [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from _common import machine, print_machine, table  # benchmarks/ is on sys.path when run as a script

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results" / "compile_time.json"
ROWS = [
    ("wildlife MAPPO pse=pse (the default job)", "env=wildlife"),
    ("wildlife MAPPO pse=none", "env=wildlife pse=none"),
    ("navigation MAPPO-GRU pse=pse", "env=cooperative_navigation alg.recurrent=true"),
    ("navigation QMIX pse=pse", "env=cooperative_navigation alg=qmix"),
    ("wildlife MADDPG pse=none", "env=wildlife alg=maddpg pse=none"),
]
PARTS = [
    ("default job: adaptive PSE (measurement every 10 updates)", "env=wildlife"),
    ("PSE at a fixed weight (no measurement)", "env=wildlife pse.weight=0.1"),
    ("naive augmentation (pse=da)", "env=wildlife pse=da"),
    ("plain MAPPO (pse=none)", "env=wildlife pse=none"),
]
STEPS = 16_000


def run(overrides: str, rolled: bool, folder: Path, seeds: int = 2) -> dict:
    # no compilation cache, so that every run compiles
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["PSE_JAX_ROLLED_THREEFRY"] = "1" if rolled else "0"
    cmd = [
        sys.executable,
        "-m",
        "pse_jax.train",
        *overrides.split(),
        f"total_steps={STEPS}",
        f"seeds={seeds}",
        "progress=false",
        "compile_cache=false",
        f"out={folder}",
    ]
    subprocess.run(cmd, env=env, check=True, capture_output=True, cwd=HERE.parent)
    s = json.loads((folder / "summary.json").read_text())
    return {"compile_time_s": s["compile_time_s"], "env_steps_per_s": s["env_steps_per_s"]}


def write(out: Path, name: str, info: dict, args, results: list) -> int:
    """The benchmark's JSON: its name, the machine, the budget, the repeats and the rows."""
    record = {"benchmark": name, "machine": info, "steps": STEPS, "repeats": args.repeats}
    out.write_text(json.dumps({**record, "results": results}, indent=2) + "\n")
    print(f"\nwrote {out}")
    return 0


def parts(args, info) -> int:
    """``--parts``: compile seconds of the default job's variants, unrolled lowering, 4 seeds."""
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, overrides) in enumerate(PARTS):
            runs = [
                run(overrides, False, Path(tmp) / f"p{i}-{r}", seeds=4) for r in range(args.repeats)
            ]
            med = statistics.median(x["compile_time_s"] for x in runs)
            results.append(
                {
                    "name": name,
                    "command": f"python -m pse_jax.train {overrides} total_steps={STEPS} seeds=4",
                    "runs": runs,
                    "median_compile_time_s": med,
                }
            )
            print(f"  {name}: compile {med:.1f} s", flush=True)
    print(
        table(
            ["run", "compile s (median)"],
            [[r["name"], f"{r['median_compile_time_s']:.1f}"] for r in results],
        )
    )
    out = Path(args.out or HERE / "results" / "compile_parts.json")
    return write(out, "compile_time --parts", info, args, results)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    ap.add_argument("--parts", action="store_true", help="the default job's compile, part by part")
    args = ap.parse_args(argv)
    info = machine()
    print_machine(info)
    if args.parts:
        return parts(args, info)
    args.out = args.out or str(DEFAULT_OUT)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, overrides) in enumerate(ROWS):
            runs = {"rolled": [], "unrolled": []}
            for r in range(args.repeats):
                for kind in ("rolled", "unrolled"):
                    runs[kind].append(
                        run(overrides, kind == "rolled", Path(tmp) / f"r{i}-{kind}-{r}")
                    )
            med = {
                k: {
                    m: statistics.median(x[m] for x in v)
                    for m in ("compile_time_s", "env_steps_per_s")
                }
                for k, v in runs.items()
            }
            row = {
                "name": name,
                "command": f"python -m pse_jax.train {overrides} total_steps={STEPS} seeds=2",
                "runs": runs,
                "median": med,
                "compile_ratio": med["unrolled"]["compile_time_s"]
                / med["rolled"]["compile_time_s"],
                "speed_ratio": med["unrolled"]["env_steps_per_s"]
                / med["rolled"]["env_steps_per_s"],
            }
            results.append(row)
            print(
                f"  {name}: compile {med['rolled']['compile_time_s']:.1f} -> "
                f"{med['unrolled']['compile_time_s']:.1f} s, speed x{row['speed_ratio']:.2f}",
                flush=True,
            )
    print(
        table(
            [
                "run",
                "compile rolled s",
                "compile unrolled s",
                "unrolled/rolled compile",
                "unrolled/rolled steps/s",
            ],
            [
                [
                    r["name"],
                    f"{r['median']['rolled']['compile_time_s']:.1f}",
                    f"{r['median']['unrolled']['compile_time_s']:.1f}",
                    f"{r['compile_ratio']:.2f}",
                    f"{r['speed_ratio']:.2f}",
                ]
                for r in results
            ],
        )
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return write(out, "compile_time", info, args, results)


if __name__ == "__main__":
    sys.exit(main())
