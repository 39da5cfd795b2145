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
keep_root=results/pse_modes/runs
# shellcheck source=../cell.sh
source results/cell.sh
variant=${VARIANT:-fade0}
case $variant in
  fade0) extra="pse.fade=0 pse.adaptive_scale=1.0" ;;
  scale0.1) extra="pse.adaptive_scale=0.1" ;;
  *) echo "unknown VARIANT $variant" >&2; exit 2 ;;
esac
task=${TASK:-wildlife}
for level in ${LEVELS:-6 9}; do
  if [ "$task" = navigation ]; then
    # shellcheck disable=SC2086
    cell "navigation-d4-noise$level-adaptive-$variant" env=cooperative_navigation env.noise=$level pse=pse pse.weight=adaptive $extra
  else
    # shellcheck disable=SC2086
    cell "wildlife-d4-drift$level-adaptive-$variant" env=wildlife env.group=d4 env.noise=$level total_steps=100000 \
      pse=pse pse.weight=adaptive $extra
  fi
done
