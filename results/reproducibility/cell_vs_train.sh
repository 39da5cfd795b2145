#!/bin/bash
# a sweep cell against train with the same seed; default vmap and vmap_runs=1
set -e
cd "$(git rev-parse --show-toplevel)"
O=${1:-/tmp/cell_vs_train}; rm -rf $O; mkdir -p $O
C="env=wildlife seeds=4 total_steps=48000 progress=false checkpoint_every=600"
python -m pse_jax.train $C out=$O/train > $O/train.log 2>&1
python -m pse_jax.sweep $C env.noise=0,3 out=$O/sweep > $O/sweep.log 2>&1
python -m pse_jax.train $C vmap_runs=1 out=$O/train1 > $O/train1.log 2>&1
python -m pse_jax.sweep $C env.noise=0,3 vmap_runs=1 out=$O/sweep1 > $O/sweep1.log 2>&1
python results/reproducibility/compare_rows.py $O > results/reproducibility/cell_vs_train.json
