"""What the benchmark scripts share: the machine they ran on and plain-text tables."""

from __future__ import annotations

import os
import platform

import jax

from envs.core import available
from pse_jax.threefry_cpu import use_unrolled_threefry_on_cpu

use_unrolled_threefry_on_cpu()  # as the command lines do (benchmarks time this project's programs)

# Envs timed by a benchmark of their own (an MJX step is ~1000x a kinematic one on this CPU).
TIMED_ELSEWHERE = {"formation": "benchmarks/mjx_throughput.py"}


def benchmark_envs() -> tuple[str, ...]:
    """The installed envs the general benchmarks loop over."""
    return tuple(n for n in available() if n not in TIMED_ELSEWHERE)


def machine() -> dict:
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "devices": [str(d) for d in jax.devices()],
        "backend": jax.default_backend(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "jax": jax.__version__,
        "loadavg_1_5_15": [round(x, 2) for x in load] if load else None,
    }


def print_machine(m: dict) -> None:
    print(
        f"machine: jax {m['jax']} on {m['backend']}, devices={m['devices']}, "
        f"cpu_count={m['cpu_count']}, loadavg={m['loadavg_1_5_15']}",
        flush=True,
    )


def table(header, rows) -> str:
    cells = [[str(h) for h in header]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    line = lambda r: "  ".join(
        c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))
    )  # noqa: E731
    return "\n".join(
        [line(cells[0]), "  ".join("-" * w for w in widths)] + [line(r) for r in cells[1:]]
    )
