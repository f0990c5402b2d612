#!/usr/bin/env bash
# Redeploy the maps of a `sample_efficiency.py run --maps DIR` sweep on more deploy seeds
# (10 episodes each), so that a comparison of two sweeps is scored on 30 episodes per map.
# Usage: bash docs/results/design/redeploy_se.sh MAPS_DIR TASK "SAMPLES1 SAMPLES2 ..." "SEEDS" "DEPLOY_SEEDS" OUT_DIR
# Reads MAPS_DIR/<task>-<samples>-s<seed>.json, writes OUT_DIR/<task>/deploys/<samples>-s<seed>_ds<D>.json
# (a folder of its own: the sweep's summarize reads every <task>/*-s*.json as a record).
set -euo pipefail
cd "$(dirname "$0")/../../.."
MAPS=$1; TASK=$2; BUDGETS=$3; SEEDS=$4; DSEEDS=$5; OUT=$6/$2/deploys
BIN=${LUMOS_BIN:-target/release/lumos}
mkdir -p "$OUT"
for n in $BUDGETS; do for seed in $SEEDS; do for ds in $DSEEDS; do
  map=$MAPS/$TASK-$n-s$seed.json
  dep=$OUT/$n-s${seed}_ds$ds.json
  [ -s "$dep" ] && continue
  nice -n 5 "$BIN" deploy --task "$TASK" --undo "$map" --episodes 10 --worlds 10 --seed "$ds" \
    --wait polite --rows source,lifted --json > "$dep"
  python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print(sys.argv[1], round(d['ratio_lifted_over_source'], 3))" "$dep"
done; done; done
