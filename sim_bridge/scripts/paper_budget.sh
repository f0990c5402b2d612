#!/usr/bin/env bash
# ‖Û − U*‖_max for every Rotated and Fusion task at the paper's budget: one action
# sequence, 5000 target rollouts of length d_T (+1 for the affine bias), 5000 source
# rollouts, seeded uniform-random actions. Writes docs/results/paper_budget/<task>.json.
#   bash sim_bridge/scripts/paper_budget.sh [task ...]
set -euo pipefail
cd "$(dirname "$0")/../.."
out=docs/results/paper_budget
mkdir -p "$out"
tasks=("$@")
[ ${#tasks[@]} -gt 0 ] || tasks=(rotated-swimmer rotated-halfcheetah rotated-walker2d fusion-swimmer fusion-halfcheetah fusion-walker2d rotated-ant fusion-ant)
for t in "${tasks[@]}"; do
  echo "== $t"
  target/release/lumos calibrate --task "$t" --rollouts 5000 --seed 0 --sims 1 \
    --out "models/maps/paper-budget/$t.json" --json > "$out/$t.json"
done
