#!/usr/bin/env bash
# Seeds 0-4 of the two end-to-end test budgets, to justify the tests' tolerances.
# Writes docs/results/tolerance/<task>-seed<S>.json.
set -euo pipefail
cd "$(dirname "$0")/../.."
out=docs/results/tolerance; mkdir -p "$out"
for s in 0 1 2 3 4; do
  target/release/lumos calibrate --task rotated-swimmer --rollouts 2000 --source-rollouts 10000 \
    --horizon 40 --seed $s --out /tmp/tol-rs.json --json > "$out/rotated-swimmer-seed$s.json"
  target/release/lumos calibrate --task fusion-halfcheetah --rollouts 400 --source-rollouts 2000 \
    --seed $s --sims 2 --out /tmp/tol-fh.json --json > "$out/fusion-halfcheetah-seed$s.json"
done
