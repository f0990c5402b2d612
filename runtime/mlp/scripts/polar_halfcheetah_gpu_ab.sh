#!/bin/bash
# Several PolarHalfCheetah arms at once on one GPU (session 21): each ARM is "TAG:SEEDS:CALIBRATE-FLAGS", run
# by polar_halfcheetah_gpu.sh in the background with RES=/tmp/phc_res; the machine, a GPU-utilisation trace
# and every arm's log, reports, maps and deploys come back as one archive $OUT/phc_ab.tgz (a device call
# returns only a few files). One small network trains far below the H100's capacity, so arms share it.
# Six arms at once took 5.9-6.6 min each on one H100 (session 21), so CAL_S, each calibration's limit, defaults
# to 560 s here; the trace gpu_util.csv is of the last call (a warm machine keeps the rest of /tmp/phc_res).
# usage (repo root): [CAL_S=560] bash runtime/mlp/scripts/polar_halfcheetah_gpu_ab.sh ARM...
#   bash runtime/mlp/scripts/polar_halfcheetah_gpu_ab.sh "m1fl:4:--fast-loss --train-parallel 4" \
#        "m1fl_src100:3 4:--fast-loss --train-parallel 4 --source-rollouts 100"
D=$(dirname "$0")
export CAL_S=${CAL_S:-560}
. $D/gpu_env.sh   # once here, before the arms: they would race on the wheels' first install
R=/tmp/phc_res; mkdir -p $R
(nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; nproc; python3 --version) > $R/machine.txt 2>&1
nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv,noheader -l 10 > $R/gpu_util.csv 2>&1 &
U=$!
pids=()
for arm in "$@"; do
  tag=${arm%%:*}; rest=${arm#*:}; seeds=${rest%%:*}; flags=${rest#*:}
  TAG=$tag RES=$R EXTRA="$flags" bash $D/polar_halfcheetah_gpu.sh "$seeds" > $R/${tag}_s${seeds// /_}.log 2>&1 &
  pids+=($!)
done
wait "${pids[@]}"
kill $U 2>/dev/null
cat $R/*.log
tar czf $OUT/phc_ab.tgz -C $R .
