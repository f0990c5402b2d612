#!/usr/bin/env bash
# Designed vs source-anchored vs random action sequences: calibrate at a few target
# budgets, then deploy pi_S o U^ on the target (10 episodes, 10 worlds, seed 0).
# Usage: bash docs/results/design/run_design_compare.sh TASK HORIZON SEQUENCES "R1 R2 ..." "SEEDS" [SOURCE_ROLLOUTS] [DESIGN_BUDGET]
# Env: ACTIONS (default "design random source"), DESIGN_CRITERION (default min-eig),
# WEIGHTS (default uniform; noise adds --weights noise and the suffix -noise to the name),
# RIDGE (default none; e.g. twin adds --ridge twin and the suffix -ridge<R>: the Ants' fit),
# DESIGN_START (default random; source adds --design-start source and the suffix -from-source
# to the design's name), DESIGN_SPREAD (adds --design-spread and the suffix -spread<F>).
# Writes docs/results/design/<task>/<name>-r<R>-s<seed>.{calibrate,deploy}.json, name =
# random | source | design-<criterion>, then -noise with WEIGHTS=noise
set -euo pipefail
cd "$(dirname "$0")/../../.."
TASK=$1; H=$2; SEQ=$3; BUDGETS=$4; SEEDS=$5; SRC=${6:-2000}; DB=${7:-4096}
BIN=${LUMOS_BIN:-target/release/lumos}
OUT=docs/results/design/$TASK; mkdir -p "$OUT" /tmp/design-maps
CRIT=${DESIGN_CRITERION:-min-eig}
WEIGHTS=${WEIGHTS:-uniform}
for seed in $SEEDS; do
  for actions in ${ACTIONS:-design random source}; do
    name=$actions
    if [ "$actions" = design ]; then
      name=design-$CRIT
      [ "${DESIGN_START:-random}" = random ] || name=$name-from-$DESIGN_START
      [ -z "${DESIGN_SPREAD:-}" ] || name=$name-spread$DESIGN_SPREAD
    fi
    [ "$WEIGHTS" = uniform ] || name=$name-$WEIGHTS
    [ -z "${RIDGE:-}" ] || name=$name-ridge$RIDGE
    for r in $BUDGETS; do
      base=$OUT/$name-r$r-s$seed
      [ -s "$base.deploy.json" ] && continue
      extra=()
      if [ "$actions" = design ]; then
        extra=(--design-budget "$DB" --design-criterion "$CRIT" --design-start "${DESIGN_START:-random}")
        [ -z "${DESIGN_SPREAD:-}" ] || extra+=(--design-spread "$DESIGN_SPREAD")
      fi
      extra+=(--weights "$WEIGHTS")
      [ -z "${RIDGE:-}" ] || extra+=(--ridge "$RIDGE")
      map=/tmp/design-maps/$TASK-$name-r$r-s$seed.json
      nice -n 5 "$BIN" calibrate --task "$TASK" --actions "$actions" --rollouts "$r" \
        --source-rollouts "$SRC" --horizon "$H" --sequences "$SEQ" --seed "$seed" "${extra[@]}" \
        --out "$map" --json > "$base.calibrate.json"
      nice -n 5 "$BIN" deploy --task "$TASK" --undo "$map" --episodes 10 --worlds 10 --seed 0 \
        --wait polite --rows source,lifted --json > "$base.deploy.json"
      python3 - "$base" <<'PY'
import json, sys
b = sys.argv[1]
c = json.load(open(b + ".calibrate.json")); d = json.load(open(b + ".deploy.json"))
rows = {r["row"]: r for r in d["rows"]}
print(f'{b}: target {c["target_samples"]} err {c["undo_error_max"]} lmin {c["lambda_min"]:.3e} '
      f'ratio {rows["lifted"]["return_mean"] / rows["source"]["return_mean"]:.3f}')
PY
    done
  done
done
