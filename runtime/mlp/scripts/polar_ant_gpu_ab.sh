#!/bin/bash
# Several PolarAnt arms at once on one GPU (session 23, issue 9 on a Polar task): each ARM is
# "TAG:SEEDS:CALIBRATE-FLAGS", run by polar_ant_gpu.sh in the background with RES=/tmp/pa_res, SIMS=2 and
# TP=2 (16 cores among the arms); the machine, a GPU-utilisation trace and every arm's log, reports, maps and
# deploys come back as one archive $OUT/pa_ab.tgz. A warm machine keeps /tmp/pa, so a second call resumes
# an arm that ran past CAL_S from its checkpoint.
# usage (repo root): [CAL_S=480] [EPOCHS=400] bash runtime/mlp/scripts/polar_ant_gpu_ab.sh ARM...
#   bash runtime/mlp/scripts/polar_ant_gpu_ab.sh "r1_random:0 1:--rollouts 1" \
#        "r1_design:0 1:--rollouts 1 --actions design --design-criterion snr --design-budget 8000"
D=$(dirname "$0")
export CAL_S=${CAL_S:-480} SIMS=${SIMS:-2} TP=${TP:-2} DEPLOY_SEEDS
. $D/gpu_env.sh   # once here, before the arms: they would race on the wheels' first install
R=/tmp/pa_res; mkdir -p $R
nvidia-smi --query-gpu=timestamp,utilization.gpu,memory.used --format=csv,noheader -l 10 > $R/gpu_util.csv 2>&1 &
U=$!
pids=()
for arm in "$@"; do
  tag=${arm%%:*}; rest=${arm#*:}; seeds=${rest%%:*}; flags=${rest#*:}
  TAG=$tag RES=$R EXTRA="$flags" bash $D/polar_ant_gpu.sh "$seeds" ${EPOCHS:-400} > $R/${tag}_s${seeds// /_}.log 2>&1 &
  pids+=($!)
done
wait "${pids[@]}"
kill $U 2>/dev/null
(lscpu | grep 'Model name'; uptime) >> $R/machine.txt
cat $R/*.log
tar czf $OUT/pa_ab.tgz -C $R .
