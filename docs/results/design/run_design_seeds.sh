#!/usr/bin/env bash
# Designed against random (and source-anchored) action sequences over many calibration seeds, every map scored on
# EPISODES (default 100) deploy episodes (session 22). Jobs run JOBS at a time (default: the
# machine's cores minus 2); a job whose deploy file exists is skipped, so a cut-off run resumes.
# usage (repo root):
#   bash docs/results/design/run_design_seeds.sh TASK HORIZON SEQUENCES "DESIGN R..." "RANDOM R..." "SEEDS" OUT
#   e.g. bash docs/results/design/run_design_seeds.sh rotated-halfcheetah 90 2 "10 25 50 100" "10 25 50 100 250" "$(seq -s' ' 0 9)" docs/results/design_seeds/rotated-halfcheetah
# Env: LUMOS_BIN, SRC (source rollouts, 2000), DB (design budget, 2048), CRIT (snr), WEIGHTS (noise),
#   EPISODES (100), JOBS, MAPS (where maps go; default OUT/maps: LIN maps are a few kB),
#   SOURCE_R (budgets R for source-anchored sequences, --actions source: the paper's other choice),
#   EXTRA (more calibrate flags for every choice, e.g. "--ridge twin" for the Ants), DESIGN_EXTRA (for the
#   design only, e.g. "--design-start source --design-spread 0.02"), SUFFIX (appended to every name).
# Every choice is calibrated exactly as sample_efficiency.py / run_design_compare.sh do
# (lumos calibrate --actions design|random --weights noise ...); only the sequences differ. The deploy
# runs the lifted row only; OUT/source.deploy.json is pi_S on the source task on the same EPISODES
# initial states (the same --seed and --worlds), run once, and seeds_table.py pairs the episodes.
set -euo pipefail
cd "$(dirname "$0")/../../.."
TASK=$1; H=$2; SEQ=$3; RD=$4; RR=$5; SEEDS=$6; OUT=$7
export TASK H SEQ OUT
export BIN=${LUMOS_BIN:-target/release/lumos} SRC=${SRC:-2000} DB=${DB:-2048} CRIT=${CRIT:-snr}
export WEIGHTS=${WEIGHTS:-noise} EPISODES=${EPISODES:-100} MAPS=${MAPS:-$OUT/maps}
export EXTRA=${EXTRA:-} DESIGN_EXTRA=${DESIGN_EXTRA:-} SUFFIX=${SUFFIX:-}
JOBS=${JOBS:-$(( $(nproc) > 3 ? $(nproc) - 2 : 1 ))}
mkdir -p "$OUT" "$MAPS"

job() {  # ACTIONS R SEED
  local actions=$1 r=$2 seed=$3 name base map
  name=$actions; [ "$actions" = design ] && name=design-$CRIT
  name=$name-$WEIGHTS${SUFFIX:-}
  base=$OUT/$name-r$r-s$seed; map=$MAPS/$name-r$r-s$seed.json
  [ -s "$base.deploy.json" ] && return 0
  local extra=(--weights "$WEIGHTS" ${EXTRA:-})
  [ "$actions" = design ] && extra+=(--design-budget "$DB" --design-criterion "$CRIT" ${DESIGN_EXTRA:-})
  if ! "$BIN" calibrate --task "$TASK" --actions "$actions" --rollouts "$r" --source-rollouts "$SRC" \
      --horizon "$H" --sequences "$SEQ" --seed "$seed" "${extra[@]}" --out "$map" --json \
      > "$base.calibrate.json" 2> "$base.calibrate.err"; then
    echo "$base: calibrate failed: $(tail -1 "$base.calibrate.err")"; return 0
  fi
  if ! "$BIN" deploy --task "$TASK" --undo "$map" --episodes "$EPISODES" --worlds 10 --seed 0 \
      --wait polite --rows lifted --json > "$base.deploy.tmp" 2> "$base.deploy.err"; then
    echo "$base: deploy failed: $(tail -1 "$base.deploy.err")"; return 0
  fi
  mv "$base.deploy.tmp" "$base.deploy.json"; rm -f "$base.calibrate.err" "$base.deploy.err"
  echo "$base: done $(date +%T)"
}
export -f job

if [ ! -s "$OUT/source.deploy.json" ]; then
  { if "$BIN" deploy --task "$TASK" --episodes "$EPISODES" --worlds 10 --seed 0 --wait polite --rows source \
      --json > "$OUT/source.deploy.tmp" 2> "$OUT/source.deploy.err"; then
      mv "$OUT/source.deploy.tmp" "$OUT/source.deploy.json"; rm -f "$OUT/source.deploy.err"
    else echo "$OUT/source: deploy failed: $(tail -1 "$OUT/source.deploy.err")"; fi; } &
fi
{
  for seed in $SEEDS; do
    for r in $RD; do echo "design $r $seed"; done
    for r in $RR; do echo "random $r $seed"; done
    for r in ${SOURCE_R:-}; do echo "source $r $seed"; done
  done
} | xargs -P "$JOBS" -L 1 bash -c 'job "$@"' _
wait
