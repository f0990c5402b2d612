#!/usr/bin/env bash
# Issue 4 acceptance: pi_S o U^ on the target vs pi_S on the source, maps from
# `lumos calibrate` at the paper's budget (models/maps/paper-budget, docs/CALIBRATION.md).
# 10 episodes per row, 10 worlds stepped together (each world one episode), seed 0.
# Usage: bash docs/results/deploy/run_paper_budget.sh [tasks...]
cd "$(dirname "$0")/../../.."
tasks=${@:-rotated-swimmer rotated-halfcheetah fusion-swimmer fusion-halfcheetah rotated-walker2d rotated-ant fusion-walker2d fusion-ant}
for t in $tasks; do
  src=$(python3 -c "import json;print(json.load(open('models/tasks/$t.json'))['source'])")
  if [ ! -f models/$src/policy.pt ]; then echo "$t: no $src policy yet, skipped"; continue; fi
  target/release/lumos deploy --task $t --undo models/maps/paper-budget/$t.json --episodes 10 --worlds 10 \
    --wait polite --json > docs/results/deploy/paper-budget-$t.json 2> docs/results/deploy/paper-budget-$t.err \
    && python3 -c "import json;r=json.load(open('docs/results/deploy/paper-budget-$t.json'));print('$t', {x['row']:round(x['return_mean'],1) for x in r['rows']}, 'ratio', r['ratio_lifted_over_source'])" \
    || { echo "$t failed:"; tail -1 docs/results/deploy/paper-budget-$t.err; }
done
