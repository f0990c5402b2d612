#!/usr/bin/env bash
# Same target-sample budget as the paper (5000 rollouts x (d_T + 1) observations), spent on
# 5x longer rollouts (1000 rollouts of 5 (d_T + 1) steps) with 10000 free source rollouts:
# an over-determined system. Writes docs/results/matched_budget/<task>.json.
set -euo pipefail
cd "$(dirname "$0")/../.."
out=docs/results/matched_budget; mkdir -p "$out"
declare -A H=([rotated-swimmer]=45 [rotated-halfcheetah]=90 [rotated-walker2d]=90)
for t in "${@:-rotated-swimmer rotated-halfcheetah rotated-walker2d}"; do
  for t1 in $t; do
    target/release/lumos calibrate --task "$t1" --rollouts 1000 --source-rollouts 10000 \
      --horizon "${H[$t1]}" --seed 0 --out "models/maps/matched-budget/$t1.json" --json > "$out/$t1.json"
  done
done
