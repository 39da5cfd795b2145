#!/usr/bin/env bash
# The PSE-mode comparison of results/pse_modes/README.md: 8 seeds per cell, resumable.
#   bash results/pse_modes/run.sh            # trains every missing cell into runs/pse_modes/
#   python -m pse_jax.stats results/pse_modes/runs --out results/pse_modes   # tables with 95 % intervals
# A cell kept under results/pse_modes/runs/ is done; one with checkpoints in runs/pse_modes/ is
# resumed; others start afresh.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-python}
root=runs/pse_modes
keep_root=results/pse_modes/runs
mkdir -p "$root"
# shellcheck source=../cell.sh
source results/cell.sh

# cell names predate the default change: `pse` is fixed-weight PSE, `adaptive` the rule at scale
# 1, `adaptive-scale0.1` today's default pse=pse
declare -A MODE=(
  [none]="pse=none"
  [da]="pse=da"
  [pse]="pse=pse pse.weight=0.1"
  [adaptive]="pse=pse pse.weight=adaptive pse.adaptive_scale=1.0"
  [adaptive-scale0.1]="pse=pse pse.weight=adaptive pse.adaptive_scale=0.1"
  [transformed]="pse=pse pse.weight=0.1 pse.ratio=transformed"
)
modes=${MODES:-"none pse adaptive adaptive-scale0.1 da transformed"}

for m in $modes; do
  for level in 0 3 6 9; do
    # shellcheck disable=SC2086
    cell "wildlife-d4-drift$level-$m" env=wildlife env.group=d4 env.noise=$level total_steps=100000 ${MODE[$m]}
  done
  for level in 0 1 3; do
    # shellcheck disable=SC2086
    cell "navigation-d4-noise$level-$m" env=cooperative_navigation env.noise=$level ${MODE[$m]}
  done
done
