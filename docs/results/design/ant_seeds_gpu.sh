#!/bin/bash
# Session 23: RotatedAnt's designed (anchored) against source-anchored sequences over many calibration seeds,
# at two horizons at once on the GPU machine's 16 CPU cores: H = 53 (2 rollouts = 106 target samples) and
# H = 106 (212), 7 jobs each. The fit is the Ants' (--weights noise --ridge twin, 1,000 source rollouts), the
# design is session 15's anchored one (--design-start source --design-spread 0.02). Results land in
# docs/results/design_seeds/rotated-ant (the sweep skips finished jobs, so calls chain) and come back as
# $OUT/design_seeds_rotated-ant.tgz.
# usage (repo root, device): bash docs/results/design/ant_seeds_gpu.sh SECONDS "SEEDS H=53" "SEEDS H=106"
S=$1; SEEDS53=$2; SEEDS106=$3
. runtime/mlp/scripts/gpu_env.sh
R=docs/results/design_seeds/rotated-ant; mkdir -p $R
(lscpu | grep 'Model name'; nproc; uptime) > $R/machine_gpu.txt 2>&1
export LUMOS_BIN=/tmp/bin/lumos SRC=1000 EXTRA="--ridge twin" DESIGN_EXTRA="--design-start source --design-spread 0.02" \
  SOURCE_R=2 JOBS=${JOBS:-7}
{ SUFFIX=-ridgetwin-h53 timeout $S bash docs/results/design/run_design_seeds.sh rotated-ant 53 1 "2" "" "$SEEDS53" $R \
    > /tmp/ds_h53.log 2>&1; echo "h53 sweep exit $?"; } &
SUFFIX=-ridgetwin timeout $S bash docs/results/design/run_design_seeds.sh rotated-ant 106 1 "2" "" "$SEEDS106" $R \
  > /tmp/ds_h106.log 2>&1; echo "h106 sweep exit $?"
wait
for h in h53 h106; do grep -c done /tmp/ds_$h.log; grep -v done /tmp/ds_$h.log | tail -3; cp /tmp/ds_$h.log $R/sweep_${h}_$(date +%H%M%S).log; done
uptime
tar czf $OUT/design_seeds_rotated-ant.tgz -C docs/results/design_seeds rotated-ant
