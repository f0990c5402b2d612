#!/bin/bash
# run_design_seeds.sh on the GPU machine's CPU cores (session 22): the calibrations are CPU MuJoCo, the
# machine's 16 cores run 14 jobs at a time. Results go to docs/results/design_seeds/TASK in the device's
# copy of the tree and come back as one archive $OUT/design_seeds_TASK.tgz; copied back into the
# checkout, they travel with the next call, and the sweep skips what is done, so calls chain.
# usage (repo root, device): bash docs/results/design/design_seeds_gpu.sh SECONDS TASK H SEQ "DESIGN R" "RANDOM R" "SEEDS"
S=$1; shift; TASK=$1   # env SOURCE_R passes through to run_design_seeds.sh
. runtime/mlp/scripts/gpu_env.sh
R=docs/results/design_seeds/$TASK; mkdir -p $R
(lscpu | grep 'Model name'; nproc; uptime) > $R/machine.txt 2>&1
LUMOS_BIN=/tmp/bin/lumos timeout $S bash docs/results/design/run_design_seeds.sh "$@" $R > /tmp/ds_$TASK.log 2>&1
echo "sweep exit $?"; tail -5 /tmp/ds_$TASK.log; grep -c done /tmp/ds_$TASK.log
cp /tmp/ds_$TASK.log $R/sweep_$(date +%H%M%S).log
tar czf $OUT/design_seeds_$TASK.tgz -C docs/results/design_seeds $TASK
