#!/usr/bin/env bash
# --fast-loss and keep_freed_memory against the per-rollout loss with glibc's default allocator: trainer
# epochs/s on synthetic data of the Polar tasks' paper shapes, residual network, batches of 25 sequences
# (session 13's recipe), all inputs and a two-input branch. The variants run interleaved, REPEATS times,
# so a load change hits all of them alike; take medians. One JSON line per run on stdout.
# Usage (repo root): runtime/mlp/scripts/bench_fast_loss.sh [threads] [repeats] > out.jsonl
set -euo pipefail
THREADS=${1:-1}; REPEATS=${2:-3}
BENCH=${BENCH:-target/release/examples/bench_train}
# shape:epochs:branch
CASES=${CASES:-"500,10,105,105,105,256:3:all 500,10,105,105,105,256:3:16,17 500,10,17,17,17,128:30:all 500,10,17,17,17,128:30:11,12"}
for r in $(seq "$REPEATS"); do
  for c in $CASES; do
    IFS=: read -r shape epochs branch <<< "$c"
    b=(); [ "$branch" = all ] || b=(--branch-inputs "$branch")
    for v in "per-rollout,default-malloc:--default-malloc" "per-rollout,keep-freed:" "fast,keep-freed:--fast-loss"; do
      name=${v%%:*}; flags=${v#*:}
      "$BENCH" --shape "$shape" --epochs "$epochs" --batch 25 --threads "$THREADS" --residual "${b[@]}" $flags \
        | sed "s/^{/{\"variant\":\"$name\",\"repeat\":$r,/"
    done
  done
done
