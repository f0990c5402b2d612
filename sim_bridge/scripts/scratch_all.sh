#!/usr/bin/env bash
# Scratch-PPO baselines of the sample-efficiency experiment: every task x seed in parallel,
# one core each, for at most MINUTES minutes per call. Call it again with the same OUTDIR to
# continue (every run resumes from its own checkpoint; finished runs exit at once).
#
#   bash sim_bridge/scripts/scratch_all.sh OUTDIR MINUTES
#   TASKS="rotated-swimmer" SEEDS="0 1" STEPS=1000000 bash sim_bridge/scripts/scratch_all.sh runs/scratch 9
#   TASKS=rotated-ant VARIANT=tianshou-256 EVAL_EVERY=50000 EVAL_EPISODES=10 bash sim_bridge/scripts/scratch_all.sh runs/scratch-ant 8
#
# VARIANT (default zoo) is scratch_ppo.py's --variant, for every task of the call: the source
# task's zoo settings or one of train_ppo.VARIANTS[source]; give each variant its own OUTDIR
# (a run refuses to resume another variant's checkpoint). EVAL_EPISODES (default 5) is
# --eval-episodes. Runs go to OUTDIR/<task>-s<seed>/ (curve.json, checkpoint, log.txt). Run i is pinned to the
# i-th (mod count) CPU of the script's own affinity with one BLAS/OpenMP/torch thread, so 15 runs on 16 cores don't
# oversubscribe. A run ends on its own at MINUTES minutes (saving first), so no kill is needed.
set -euo pipefail
if [ $# -ne 2 ]; then echo "usage: $0 OUTDIR MINUTES" >&2; exit 2; fi
outdir=$1 minutes=$2
case $minutes in ''|*[!0-9.]*) echo "scratch_all: MINUTES must be a number, got '$minutes'" >&2; exit 2;; esac
cd "$(dirname "$0")/../.."
python=${LUMOS_PYTHON:-.venv/bin/python}
tasks=${TASKS:-rotated-swimmer rotated-halfcheetah fusion-halfcheetah polar-halfcheetah pixelcartpole}
seeds=${SEEDS:-0 1 2}
steps=${STEPS:-1000000}
eval_every=${EVAL_EVERY:-25000}
eval_episodes=${EVAL_EPISODES:-5}
variant=${VARIANT:-zoo}
# the CPUs this script may use (e.g. `taskset -c 2-13 bash scratch_all.sh ...`), not 0..nproc-1
cpus=($("$python" -c 'import os; print(*sorted(os.sched_getaffinity(0)))'))
cores=${#cpus[@]}
mkdir -p "$outdir"
i=0
pids=()
names=()
for t in $tasks; do
  for s in $seeds; do
    run="$outdir/$t-s$s"
    mkdir -p "$run"
    core=${cpus[$((i % cores))]}
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 \
      taskset -c "$core" "$python" sim_bridge/scripts/scratch_ppo.py --task "$t" --seed "$s" \
        --total-timesteps "$steps" --eval-every "$eval_every" --eval-episodes "$eval_episodes" \
        --variant "$variant" --out "$run" --resume \
        --max-minutes "$minutes" >> "$run/log.txt" 2>&1 &
    pids+=($!)
    names+=("$t-s$s")
    i=$((i + 1))
  done
done
echo "scratch_all: ${#pids[@]} runs (variant $variant) on $cores cores, up to $minutes min each -> $outdir"
fail=0
for k in "${!pids[@]}"; do
  if ! wait "${pids[$k]}"; then echo "scratch_all: ${names[$k]} failed: $(tail -1 "$outdir/${names[$k]}/log.txt")" >&2; fail=1; fi
done
"$python" - "$outdir" <<'PY'
import json, sys, pathlib
for p in sorted(pathlib.Path(sys.argv[1]).glob("*/curve.json")):
    c = json.loads(p.read_text())
    last = c["points"][-1] if c["points"] else None
    best = max((q["return_mean"] for q in c["points"]), default=float("nan"))
    print(f"{p.parent.name:28s} {c['status']:8s} steps {c['steps']:>8d}  last {last['return_mean'] if last else float('nan'):9.1f}"
          f"  best {best:9.1f}  wall {c['wall_s'] / 60:6.1f} min")
PY
exit $fail
