#!/usr/bin/env bash
# Why adaptive PSE trails pse=none at strong drift. Resumable.
#   VARIANT=fade0   the same cells without the early full trust (every element weighted by its
#                   measured trust from the first update)
#   VARIANT=scale0.1  a ten times sharper trust (broken elements' trust ~0.004 instead of ~0.035)
#   LEVELS="6 9"    noise levels; TASK=navigation for cooperative navigation (default: wildlife)
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-python}
root=runs/pse_modes
variant=${VARIANT:-fade0}
case $variant in
  fade0) extra="pse.fade=0" ;;
  scale0.1) extra="pse.adaptive_scale=0.1" ;;
  *) echo "unknown VARIANT $variant" >&2; exit 2 ;;
esac
task=${TASK:-wildlife}
for level in ${LEVELS:-6 9}; do
  if [ "$task" = navigation ]; then
    dir=$root/navigation-d4-noise$level-adaptive-$variant
    env_args="env=cooperative_navigation env.noise=$level"
  else
    dir=$root/wildlife-d4-drift$level-adaptive-$variant
    env_args="env=wildlife env.group=d4 env.noise=$level total_steps=100000"
  fi
  keep=results/pse_modes/runs/$(basename "$dir")
  [ -f "$keep/summary.json" ] && continue
  echo "== $(basename "$dir") ($(date +%H:%M:%S))"
  if [ -d "$dir/checkpoints" ]; then
    $PY -m pse_jax.train resume="$dir" progress=false
  else
    rm -rf "$dir"
    # shellcheck disable=SC2086
    $PY -m pse_jax.train $env_args pse=pse pse.weight=adaptive $extra seeds=8 seed=0 out="$dir" progress=false
  fi
  mkdir -p "$keep" && cp "$dir/config.yaml" "$dir/summary.json" "$dir/metrics.csv" "$keep/"
done
