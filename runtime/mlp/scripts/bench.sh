#!/usr/bin/env bash
# Trainer throughput: lumos-mlp (tch, Rust) vs the same step in PyTorch (Python), same
# shapes, same threads, same run; medians of REPEATS. Shapes are the paper's budgets
# (sequences, rollouts kept per sequence, horizon, d_T, d_S, hidden):
#   polar-halfcheetah 500,10,17,17,17,128   polar-ant 500,10,105,105,105,256
#   pixelcartpole     500,40,5,2400,2,16 (the rollouts a 1 GiB cap keeps of 500)
# Usage: runtime/mlp/scripts/bench.sh [device] [threads] [repeats]  (from the repo root;
#   BENCH=target/release/examples/bench_train, PY=.venv/bin/python by default)
set -euo pipefail
DEV=${1:-cpu}; THREADS=${2:-1}; REPEATS=${3:-3}
BENCH=${BENCH:-target/release/examples/bench_train}
PY=${PY:-.venv/bin/python}
SHAPES=${SHAPES:-"500,10,17,17,17,128:20 500,10,105,105,105,256:2 500,40,5,2400,2,16:2"}
for spec in $SHAPES; do
  shape=${spec%%:*}; epochs=${spec##*:}
  for r in $(seq "$REPEATS"); do
    "$BENCH" --shape "$shape" --epochs "$epochs" --device "$DEV" --threads "$THREADS" | sed 's/^{/{"impl":"lumos-mlp",/'
    "$PY" runtime/mlp/scripts/bench_torch.py --shape "$shape" --epochs "$epochs" --device "$DEV" --threads "$THREADS"
  done
done
