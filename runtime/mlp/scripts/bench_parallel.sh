#!/usr/bin/env bash
# --train-parallel 1 against 2 on the same calibration (polar-halfcheetah, 200 random sequences x 10 rollouts,
# session 13's recipe at 200 epochs, 3 members, one libtorch thread per network), alternating, REPEATS times.
# Prints per run the training seconds after sampling (`training_after_sampling_s`) and whether the maps are identical.
# Usage (repo root): runtime/mlp/scripts/bench_parallel.sh [repeats]
set -euo pipefail
REPEATS=${1:-2}; BIN=${LUMOS_BIN:-target/release/lumos}; T=$(mktemp -d)
for r in $(seq "$REPEATS"); do
  for p in 1 2; do
    "$BIN" calibrate --task polar-halfcheetah --method mlp --sequences 200 --rollouts 10 --source-rollouts 10 \
      --epochs 200 --final-epochs 200 --ensemble 3 --batch-sequences 25 --idle-ms 0 --device cpu --train-threads 1 \
      --branch-inputs auto --branch-outputs auto --branch-margin 1 --verify-rollouts 0 --train-parallel $p \
      --json --out $T/p$p.json > $T/p$p.report.json 2> /dev/null
    python3 -c "import json,sys; r=json.load(open('$T/p$p.report.json')); print(json.dumps({'repeat': $r, 'train_parallel': $p, 'training_after_sampling_s': r['training_after_sampling_s'], 'candidates': len(r['branch_inputs']['candidates']) + len(r['branch_outputs']['candidates'])}))"
  done
  cmp -s <(python3 -c "import json;print(json.load(open('$T/p1.json'))['layers'])") <(python3 -c "import json;print(json.load(open('$T/p2.json'))['layers'])") && echo '{"identical_layers": true}' || echo '{"identical_layers": false}'
done
