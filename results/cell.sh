# Sourced by the result scripts: `cell NAME ARGS...` trains one cell of 8 seeds into $root/NAME
# (resuming it when it has checkpoints) and keeps its small files under $keep_root/NAME; a cell
# already kept there is done.
cell() {
  local name=$1; shift
  local dir=$root/$name keep=$keep_root/$name
  if [ -f "$keep/summary.json" ]; then return; fi
  echo "== $name ($(date +%H:%M:%S))"
  if [ -d "$dir/checkpoints" ] && [ -f "$dir/config.yaml" ]; then
    $PY -m pse_jax.train resume="$dir" progress=false
  else
    rm -rf "$dir"
    $PY -m pse_jax.train "$@" seeds=8 seed=0 out="$dir" progress=false
  fi
  # the small files of a finished cell are kept with the results (checkpoints stay in runs/)
  mkdir -p "$keep" && cp "$dir/config.yaml" "$dir/summary.json" "$dir/metrics.csv" "$keep/"
}
