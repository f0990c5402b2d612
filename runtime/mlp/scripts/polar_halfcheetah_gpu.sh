#!/bin/bash
# Device run of PolarHalfCheetah LUMOS at the paper budget (85,000 target samples) on CUDA with 8 simulator
# processes, with session 13's recipe auto_out_m1 (docs/results/mlp/branch_s12/run.sh with
# --branch-inputs auto --branch-outputs auto --branch-margin 1), then lumos deploy on deploy seeds 0-2.
# Payload .gpu/ as runtime/mlp/scripts/polar_ant_gpu.sh describes.
# Without --fast-loss a seed ran past 240 s (session 20), so pass EXTRA="--fast-loss --train-parallel 4".
# TAG names the files (default gpu: polar-halfcheetah_gpu_sS.*) and RES is where they go (default $OUT), so
# that several arms can run at once on one GPU and be packed into one archive (session 21:
# runtime/mlp/scripts/polar_halfcheetah_gpu_ab.sh).
# usage (repo root): [CAL_S=240] [TAG=gpu] [RES=dir] [EXTRA="more calibrate flags"] bash runtime/mlp/scripts/polar_halfcheetah_gpu.sh "SEEDS"
SEEDS=${1:-3}; TAG=${TAG:-gpu}; RES=${RES:-$OUT}
. "$(dirname "$0")/gpu_env.sh"
W=/tmp/phc/$TAG; mkdir -p $W $RES
for s in $SEEDS; do
  m=$RES/polar-halfcheetah_${TAG}_s$s.map.json.gz
  if [ ! -s $m ]; then
    # The checkpoint stays on the machine, so a second call on a warm machine resumes a calibration
    # that ran past CAL_S instead of sampling and training again.
    echo "$TAG seed $s $(date +%T)"
    LD_PRELOAD=$TL/libtorch_cuda.so timeout ${CAL_S:-240} /tmp/bin/lumos calibrate --task polar-halfcheetah --method mlp --seed $s --sims 8 \
      --device cuda --ensemble 5 --branch-inputs auto --branch-outputs auto --branch-margin 1 --epochs 400 --final-epochs 400 --batch-sequences 25 ${EXTRA:-} \
      --checkpoint $W/s$s.ck $([ -f $W/s$s.ck ] && echo --resume $W/s$s.ck) \
      --json --out $m > $W/s$s.report.json 2>> $W/s$s.err
    echo "$TAG calibrate rc $? $(date +%T)"; tail -c 300 $W/s$s.err
  fi
  [ -s $m ] || continue
  cp $W/s$s.report.json $RES/polar-halfcheetah_${TAG}_s$s.report.json
  for ds in 0 1 2; do
    f=$RES/polar-halfcheetah_${TAG}_s$s.deploy_ds$ds.json
    timeout 90 /tmp/bin/lumos deploy --task polar-halfcheetah --undo $m --episodes 10 --worlds 10 --seed $ds --wait polite --json > $f 2> $W/s$s.deploy_ds$ds.err
    python3 -c "import json;d=json.load(open('$f'));print('$TAG seed',$s,'ds',$ds,round(d['ratio_lifted_over_source'],3),{r['row']:round(r['return_mean']) for r in d['rows']})"
  done
done
