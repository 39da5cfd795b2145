"""Where a sweep cell and the ``train`` run of its config part (``cell_vs_train.sh`` trains
both, with every run in one vmap and with ``vmap_runs=1``): per pair, the first update and column
whose ``metrics.csv`` values differ, the largest relative difference at a few updates, and the
mean return at the last update. ``python results/reproducibility/compare_rows.py FOLDER``."""

import csv
import json
import sys
from pathlib import Path

import numpy as np


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def compare(a: Path, b: Path) -> dict:
    A, B = rows(a), rows(b)
    keys = [k for k in A[0] if k != "wall_time_s"]
    first, largest = None, {}
    for ra, rb in zip(A, B):
        u = int(ra["update"])
        for k in keys:
            if ra[k] != rb[k]:
                first = first or {"update": u, "column": k}
                x, y = float(ra[k]), float(rb[k])
                largest[u] = max(largest.get(u, 0.0), abs(x - y) / (abs(x) + 1e-8))
    last = max(int(r["update"]) for r in A)

    def mean_return(R):
        return float(np.mean([float(r["episode_return"]) for r in R if int(r["update"]) == last]))

    return {
        "a": str(a),
        "b": str(b),
        "identical": first is None,
        "first_difference": first,
        "largest_relative_difference_at_update": {
            u: largest.get(u, 0.0) for u in (1, 2, 5, 10, last)
        },
        "mean_return_at_last_update": [mean_return(A), mean_return(B)],
    }


if __name__ == "__main__":
    root = Path(sys.argv[1])
    cell = "cells/env.noise=0/metrics.csv"
    print(
        json.dumps(
            {
                "what": "a sweep cell (env.noise=0 of env.noise=0,3) against train of its config, "
                "wildlife default MAPPO + PSE, 4 seeds, 30 updates",
                "command": "bash results/reproducibility/cell_vs_train.sh",
                "default (every run in one vmap)": compare(
                    root / "train/metrics.csv", root / "sweep" / cell
                ),
                "vmap_runs=1 on both": compare(root / "train1/metrics.csv", root / "sweep1" / cell),
                "train against train vmap_runs=1": compare(
                    root / "train/metrics.csv", root / "train1/metrics.csv"
                ),
            },
            indent=1,
        )
    )
