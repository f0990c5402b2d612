#!/bin/bash
# The paper's Fig. 7 for LUMOS-LIN: source-anchored vs random action sequences on
# rotated-ant at the paper budget (one sequence, 5000 target rollouts of H = d_T + 1 = 106,
# the default source rollouts), calibration seeds 0-2, then pi_S o U^ deployed (10 episodes,
# deploy seed 0). Writes docs/results/source_anchored/rotated-ant-<actions>-seed<S>.json
# (calibration report) and .deploy.json; maps go to $MAPS (default runs/fig7_maps).
#   bash docs/results/source_anchored/run_fig7.sh [SEEDS]
set -u
cd "$(dirname "$0")/../../.."
BIN=${LUMOS_BIN:-target/release/lumos}
MAPS=${MAPS:-runs/fig7_maps}; mkdir -p "$MAPS"
O=docs/results/source_anchored
for s in ${1:-0 1 2}; do
  for a in source random; do
    base=$O/rotated-ant-$a-seed$s
    [ -s $base.deploy.json ] && continue
    "$BIN" calibrate --task rotated-ant --actions $a --rollouts 5000 --seed $s --sims 1 \
      --out $MAPS/rotated-ant-$a-s$s.json --json > $base.json || { echo "calibrate $a $s failed"; continue; }
    "$BIN" deploy --task rotated-ant --undo $MAPS/rotated-ant-$a-s$s.json --episodes 10 --worlds 10 --seed 0 \
      --wait polite --rows source,lifted --json > $base.deploy.json
  done
done
