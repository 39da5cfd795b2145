#!/usr/bin/env bash
# Feed-forward against GRU policies at the default budget (supplement Table 1 implies a recurrent
# policy): 8 seeds per cell, resumable, like results/pse_modes/run.sh.
#   bash results/recurrent/run.sh
#   python -m pse_jax.stats results/recurrent/runs --out results/recurrent
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-python}
root=runs/recurrent
keep_root=results/recurrent/runs
mkdir -p "$root"
# shellcheck source=../cell.sh
source results/cell.sh

# shellcheck disable=SC2086
for mode in ${MODES:-none pse}; do
  weight=""; [ "$mode" = pse ] && weight="pse.weight=0.1"  # fixed-weight PSE, as these cells were trained
  for task in wildlife cooperative_navigation; do
    cell "$task-$mode-ff" env=$task pse=$mode $weight
    cell "$task-$mode-gru" env=$task pse=$mode $weight alg.recurrent=true
  done
done
