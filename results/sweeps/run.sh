#!/usr/bin/env bash
# The paper's experiments as sweeps (results/sweeps/README.md): 8 seeds, default budgets, resumable.
#   bash results/sweeps/run.sh                 # every sweep not yet kept under results/sweeps/
#   SWEEPS="wildlife-c4" bash results/sweeps/run.sh
# A sweep trains into runs/sweeps/<name>/ (checkpoints stay there); an unfinished one is resumed.
# Its small files (sweep.yaml, table.md, cells.csv, figures, each cell's config and summary, and
# the tidy metrics gzipped) are then kept under results/sweeps/<name>/.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-python}

declare -A SWEEP=(
  # the re-measure at the defaults of results/README.md (pse.images=1, pse.floor=0.05, pse.replay=real)
  [wildlife-c4]="env=wildlife env.group=c4 env.noise=0,3,6,9 pse=pse,none,da"
  [wildlife-d4]="env=wildlife env.group=d4 env.noise=0,3,6,9 pse=pse,none,da"
  [navigation]="env=cooperative_navigation env.noise=0,1,2,4 pse=pse,none,da"
  [navigation-rough]="env=cooperative_navigation env.noise=2 env.noise_mean=0 pse=pse,none,da"
  [predator-prey]="env=predator_prey env.noise=0,2,4 pse=pse,none,da"
  # QMIX and MADDPG at the current defaults (images drawn when a batch is drawn; the offpolicy-*
  # folders below hold the same grids under the old rule, every image stored)
  [maddpg-navigation]="env=cooperative_navigation alg=maddpg env.noise=0,2 pse=pse,none,da"
  [maddpg-wildlife]="env=wildlife alg=maddpg env.noise=0,6 pse=pse,none,da"
  [qmix-navigation]="env=cooperative_navigation alg=qmix env.noise=0,2 pse=pse,none,da"
  [qmix-wildlife]="env=wildlife alg=qmix env.noise=0,6 pse=pse,none,da"
  # GRU policies: the rollout tracks 1 + K behaviour streams (pse.images=1) or all |G| (pse.images=all)
  [wildlife-d4-gru]="env=wildlife env.group=d4 env.noise=0,6 alg.recurrent=true pse=pse,none,da"
  [wildlife-d4-gru-images-all]="env=wildlife env.group=d4 env.noise=0,6 alg.recurrent=true pse=pse pse.images=all"
  # how many images per sample (pse.images): the measurement behind the default K=1 (docs/design.md §2)
  [navigation-images]="env=cooperative_navigation env.noise=0,2 pse=pse pse.images=2,4,all"
  [wildlife-d4-images]="env=wildlife env.group=d4 env.noise=0,6 pse=pse pse.images=1,2,4,all"
  # ---- the sweeps below ran under the rules of their time (every image, pse.images=all; the
  # off-policy ones with every image stored, pse.replay=images): their folders are kept as they
  # were made; rerunning them today would train under the current defaults
  # (one algorithm per sweep, each short enough for one sitting: QMIX with PSE is the costliest)
  # QMIX on wildlife: none and da in one sweep; pse (~5x their cost) one sweep per drift level
  [offpolicy-wildlife-qmix-none-da]="env=wildlife alg=qmix env.noise=0,6 pse=none,da"
  # (both levels in one sweep, 16 runs: ~1.5 h on 2 cores, resumable; or one level per sweep)
  [offpolicy-wildlife-qmix-pse]="env=wildlife alg=qmix env.noise=0,6 pse=pse"
  [offpolicy-wildlife-qmix-pse-0]="env=wildlife alg=qmix env.noise=0 pse=pse"
  [offpolicy-wildlife-qmix-pse-6]="env=wildlife alg=qmix env.noise=6 pse=pse"
  # navigation: one sweep per mode, each short enough for one sitting (QMIX's pse group took ~2 h
  # on wildlife); the three are combined into offpolicy-navigation-<alg>/ below
  [offpolicy-navigation-qmix-none]="env=cooperative_navigation alg=qmix env.noise=0,2 pse=none"
  [offpolicy-navigation-qmix-da]="env=cooperative_navigation alg=qmix env.noise=0,2 pse=da"
  [offpolicy-navigation-qmix-pse]="env=cooperative_navigation alg=qmix env.noise=0,2 pse=pse"
  # the same pse group split by level (8 runs each: 52 min alone on 2 cores on 2026-12-22, up to ~1.5 h on slow days) for shorter sittings
  [offpolicy-navigation-qmix-pse-0]="env=cooperative_navigation alg=qmix env.noise=0 pse=pse"
  [offpolicy-navigation-qmix-pse-2]="env=cooperative_navigation alg=qmix env.noise=2 pse=pse"
  [offpolicy-navigation-maddpg-none]="env=cooperative_navigation alg=maddpg env.noise=0,2 pse=none"
  [offpolicy-navigation-maddpg-da]="env=cooperative_navigation alg=maddpg env.noise=0,2 pse=da"
  [offpolicy-navigation-maddpg-pse]="env=cooperative_navigation alg=maddpg env.noise=0,2 pse=pse"
  # the diagnosis of wildlife-c4's loss at drift 6 and 9: no early full trust of broken elements
  [wildlife-c4-fade0]="env=wildlife env.group=c4 env.noise=6,9 pse=pse pse.fade=0"
  # whether pse.fade=0 should be the default: the levels the diagnosis left out, and D4
  [wildlife-c4-fade0-low]="env=wildlife env.group=c4 env.noise=0,3 pse=pse pse.fade=0"
  [wildlife-d4-fade0]="env=wildlife env.group=d4 env.noise=0,3,6,9 pse=pse pse.fade=0"
  # the default since then (pse.fade=0) on the MPE tasks, whose pse groups ran with fade 0.25
  [navigation-fade0]="env=cooperative_navigation env.noise=0,1,2,4 env.noise_mean=null,0 pse=pse pse.fade=0"
  [predator-prey-fade0]="env=predator_prey env.noise=0,1,2,4 env.noise_mean=null,0 pse=pse pse.fade=0"
  # Figure 3 under the current rule (breaking on the absolute state, images=1), C4 and D4, with
  # the approximately equivariant rival (alg.network=rpp); two static configs per sweep
  [figure3-d4-mpn]="env=wildlife env.obs=egocentric env.group=d4 env.noise=0,2,4,6,8 alg.network=mpn pse=none,pse"
  [figure3-d4-eq]="env=wildlife env.obs=egocentric env.group=d4 env.noise=0,2,4,6,8 alg.network=eqmpn,rpp pse=none"
  [figure3-c4-mpn]="env=wildlife env.obs=egocentric env.group=c4 env.noise=0,2,4,6,8 alg.network=mpn pse=none,pse"
  [figure3-c4-eq]="env=wildlife env.obs=egocentric env.group=c4 env.noise=0,2,4,6,8 alg.network=eqmpn,rpp pse=none"
  # the supplement's Figure 3 under the earlier rule (C4, pse.fade=0.25, every image, the egocentric
  # measurement that trusted drift-reversing elements; results/figure3/): MPN, MPN with PSE,
  # EQ-MPN; and the 5x5 check
  # (MPN-PSE costs ~4x the MPN, ~35 min per level on 2 cores: one sweep per level)
  [figure3-mpn]="env=wildlife env.obs=egocentric env.noise=0,2,4,6,8 alg.network=mpn pse=none"
  [figure3-mpn-pse-0]="env=wildlife env.obs=egocentric env.noise=0 alg.network=mpn pse=pse"
  [figure3-mpn-pse-2]="env=wildlife env.obs=egocentric env.noise=2 alg.network=mpn pse=pse"
  [figure3-mpn-pse-4]="env=wildlife env.obs=egocentric env.noise=4 alg.network=mpn pse=pse"
  [figure3-mpn-pse-6]="env=wildlife env.obs=egocentric env.noise=6 alg.network=mpn pse=pse"
  [figure3-mpn-pse-8]="env=wildlife env.obs=egocentric env.noise=8 alg.network=mpn pse=pse"
  [figure3-eqmpn]="env=wildlife env.obs=egocentric env.noise=0,2,4,6,8 alg.network=eqmpn pse=none"
  [figure3-5x5-mpn]="env=wildlife env.size=5 env.obs=egocentric env.noise=0 alg.network=mpn pse=none,pse"
  [figure3-5x5-eqmpn]="env=wildlife env.size=5 env.obs=egocentric env.noise=0 alg.network=eqmpn pse=none"
  # formation change (MJX), twice the default budget, where the curves flatten (docs/design.md §11):
  # flat ground, then one fixed 2 cm map (the symmetry broken), one sweep each (~40 min on 2 cores)
  [formation-flat]="env=formation env.noise=0 pse=none,pse total_steps=96000"
  [formation-rough]="env=formation env.noise=2 env.terrain_seed=0 pse=none,pse total_steps=96000"
  # QMIX (0.2 action grid) and MADDPG on flat ground at half MAPPO's budget, one sweep per mode
  # (alone on 2 cores on 2026-12-22: QMIX 10 min without PSE, 35 min with it; MADDPG ~12 and ~26 min, shared;
  # at 96k on 2026-12-23: MADDPG 15 min alone, 52 min with PSE beside two other jobs; QMIX 25 min alone)
  [formation-qmix-none]="env=formation env.noise=0 alg=qmix pse=none total_steps=48000"
  [formation-qmix-pse]="env=formation env.noise=0 alg=qmix pse=pse total_steps=48000"
  [formation-maddpg-none]="env=formation env.noise=0 alg=maddpg pse=none total_steps=48000"
  [formation-maddpg-pse]="env=formation env.noise=0 alg=maddpg pse=pse total_steps=48000"
  # the same at MAPPO's budget (96k), where the 48k curves were still rising; combined below
  [formation-qmix-96k-none]="env=formation env.noise=0 alg=qmix pse=none total_steps=96000"
  [formation-qmix-96k-pse]="env=formation env.noise=0 alg=qmix pse=pse total_steps=96000"
  [formation-maddpg-96k-none]="env=formation env.noise=0 alg=maddpg pse=none total_steps=96000"
  [formation-maddpg-96k-pse]="env=formation env.noise=0 alg=maddpg pse=pse total_steps=96000"
  # MADDPG's exploration noise at 3x its default, which a 2-seed pilot favoured (results/formation_pilot/)
  [formation-maddpg-96k-explore03]="env=formation env.noise=0 alg=maddpg pse=none alg.explore_std=0.3 total_steps=96000"
  # the rough map at twice formation-rough's budget, where PSE's formation rate was still rising at 96k
  # (one sweep per mode: ~30 and ~55 min alone on 2 cores, from the capsule columns' rates)
  [formation-rough-192k-none]="env=formation env.noise=2 env.terrain_seed=0 pse=none total_steps=192000"
  [formation-rough-192k-pse]="env=formation env.noise=2 env.terrain_seed=0 pse=pse total_steps=192000"
  # local against global per-element trust on the rough map, where the terrain breaks the
  # symmetry only in places (docs/design.md §19); today's default images=1 in both arms
  [formation-rough-local]="env=formation env.noise=2 env.terrain_seed=0 pse=pse pse.trust=global,local total_steps=96000"
)
sweeps=${SWEEPS:-"wildlife-d4 wildlife-c4 navigation navigation-rough predator-prey navigation-images wildlife-d4-images
  maddpg-navigation qmix-navigation maddpg-wildlife qmix-wildlife wildlife-d4-gru wildlife-d4-gru-images-all
  figure3-d4-mpn figure3-d4-eq figure3-c4-mpn figure3-c4-eq
  wildlife-c4-fade0 wildlife-c4-fade0-low wildlife-d4-fade0
  navigation-fade0 predator-prey-fade0
  offpolicy-wildlife-qmix-none-da offpolicy-wildlife-qmix-pse figure3-5x5-mpn figure3-5x5-eqmpn figure3-eqmpn figure3-mpn figure3-mpn-pse-8
  figure3-mpn-pse-0 figure3-mpn-pse-4 figure3-mpn-pse-2 figure3-mpn-pse-6 formation-flat formation-rough
  formation-qmix-none formation-maddpg-none formation-qmix-pse formation-maddpg-pse
  formation-maddpg-96k-none formation-maddpg-96k-pse formation-maddpg-96k-explore03 formation-qmix-96k-none formation-qmix-96k-pse
  formation-rough-192k-none formation-rough-192k-pse formation-rough-local"}

for name in $sweeps; do
  dir=runs/sweeps/$name keep=results/sweeps/$name
  if [ -f "$keep/table.md" ]; then continue; fi
  echo "== $name ($(date +%H:%M:%S))"
  if [ -f "$dir/sweep.yaml" ]; then
    $PY -m pse_jax.sweep resume="$dir" progress=false
  else
    # shellcheck disable=SC2086
    $PY -m pse_jax.sweep ${SWEEP[$name]} seeds=8 out="$dir" progress=false
  fi
  mkdir -p "$keep"
  cp "$dir"/{sweep.yaml,table.md,cells.csv,sweep.png,curves.png} "$keep/"
  gzip -c "$dir/metrics.csv" > "$keep/metrics.csv.gz"
  for cell in "$dir"/cells/*/; do
    mkdir -p "$keep/cells/$(basename "$cell")"
    cp "$cell"/{config.yaml,summary.json} "$keep/cells/$(basename "$cell")/"
  done
done

# Figure 3 in one table and figure: the four kept sweeps' cells, differences to the plain MPN
figure3="figure3-mpn figure3-mpn-pse-0 figure3-mpn-pse-2 figure3-mpn-pse-4 figure3-mpn-pse-6 figure3-mpn-pse-8
  figure3-eqmpn figure3-5x5-mpn figure3-5x5-eqmpn"
ready=1
for name in $figure3; do [ -f "results/sweeps/$name/table.md" ] || ready=0; done
if [ "$ready" = 1 ] && [ ! -f results/figure3/table.md ]; then
  # shellcheck disable=SC2046
  $PY -m pse_jax.stats $(printf 'results/sweeps/%s ' $figure3) --out results/figure3 --baseline none-mpn \
    --metrics capture,episode_length
fi

# The sweeps trained in parts: one table against plain training and, where a part holds naive
# augmentation, one against it (vs-da/), over the kept parts' cells
combine() {  # combine NAME PART...
  local name=$1; shift
  local parts ready=1
  parts=$(printf "results/sweeps/$name-%s " "$@")
  for part in $parts; do [ -f "$part/table.md" ] || ready=0; done
  if [ "$ready" = 1 ] && [ ! -f "results/sweeps/$name/table.md" ]; then
    # shellcheck disable=SC2086
    $PY -m pse_jax.stats $parts --out "results/sweeps/$name"
    case " $* " in  # a table against naive augmentation where a part holds it (formation has none)
      *da*)
        # shellcheck disable=SC2086
        $PY -m pse_jax.stats $parts --out "results/sweeps/$name/vs-da" --baseline da ;;
    esac
  fi
}
combine formation-qmix none pse
combine formation-maddpg none pse
combine formation-qmix-96k none pse
combine formation-maddpg-96k none pse
combine formation-rough-192k none pse
