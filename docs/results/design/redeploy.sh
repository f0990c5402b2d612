#!/usr/bin/env bash
# Redeploy maps of run_design_compare.sh on more deploy seeds (10 episodes each), to see
# how much of a comparison is the deployment's own noise.
# Usage: bash docs/results/design/redeploy.sh TASK "NAME1 NAME2 ..." "R1 R2 ..." "SEEDS" "DEPLOY_SEEDS"
# Reads /tmp/design-maps/<task>-<name>-r<R>-s<seed>.json (written by run_design_compare.sh),
# writes docs/results/design/<task>/<name>-r<R>-s<seed>.deploy_ds<D>.json.
set -euo pipefail
cd "$(dirname "$0")/../../.."
TASK=$1; NAMES=$2; BUDGETS=$3; SEEDS=$4; DSEEDS=$5
BIN=${LUMOS_BIN:-target/release/lumos}
OUT=docs/results/design/$TASK
for name in $NAMES; do for r in $BUDGETS; do for seed in $SEEDS; do for ds in $DSEEDS; do
  map=/tmp/design-maps/$TASK-$name-r$r-s$seed.json
  dep=$OUT/$name-r$r-s$seed.deploy_ds$ds.json
  [ -s "$dep" ] && continue
  nice -n 5 "$BIN" deploy --task "$TASK" --undo "$map" --episodes 10 --worlds 10 --seed "$ds" \
    --wait polite --rows source,lifted --json > "$dep"
  python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print(sys.argv[1], round(d['ratio_lifted_over_source'], 3))" "$dep"
done; done; done; done
