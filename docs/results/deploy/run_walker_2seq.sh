#!/usr/bin/env bash
# 2-sequence LIN maps for the Walker2d targets at the paper's target budgets (the recipe that worked for HalfCheetah).
cd "$(dirname "$0")/../../.."
mkdir -p runs/w2seq
nice target/release/lumos calibrate --task rotated-walker2d --rollouts 500 --horizon 90 --sequences 2 --source-rollouts 10000 --sims 2 \
  --out models/maps/matched-budget/rotated-walker2d-2seq.json --json > docs/results/deploy/matched-2seq-rotated-walker2d-calibrate.json 2> runs/w2seq/rot.err
echo "rotated done $?"
nice target/release/lumos calibrate --task fusion-walker2d --rollouts 2500 --horizon 171 --sequences 2 --source-rollouts 5000 --sims 2 \
  --out models/maps/matched-budget/fusion-walker2d-2seq.json --json > docs/results/deploy/matched-2seq-fusion-walker2d-calibrate.json 2> runs/w2seq/fus.err
echo "fusion done $?"
