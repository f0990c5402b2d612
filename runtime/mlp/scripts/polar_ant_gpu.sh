#!/bin/bash
# Device run of PolarAnt LUMOS at the paper budget on CUDA with 8 simulator processes, then lumos deploy of
# each map on deploy seeds 0-2. Flags as the VM recipe (docs/results/mlp/polar_ant_s17/run.sh): the branch's
# inputs and outputs chosen from the data (one-standard-error rule), --fast-loss, --train-parallel 4.
# Payload, carried as the ignored folder .gpu/: .gpu/w/*.whl (mujoco 4.0.1, mujoco-core, iceoryx2 0.10.0,
# gymnasium 1.4.0 and their pure deps, cp312 manylinux wheels), .gpu/bin/lumos.gz (the stripped release
# binary, gzip) and optionally .gpu/bin/bench_train.gz (the lumos-mlp example, for STEP=slopes). The wheels:
#   python3 -m pip download -q --no-deps --only-binary=:all:
#   --python-version 3.12 --implementation cp --platform manylinux_2_34_x86_64 --platform manylinux_2_28_x86_64
#   --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d .gpu/w
#   mujoco==4.0.1 mujoco-core==4.0.1 iceoryx2==0.10.0 glfw pyopengl etils gymnasium==1.4.0 farama-notifications
#   cloudpickle typing-extensions.
# A device call runs at most 10 min, so the calibration checkpoints to /tmp/pa (kept on a warm machine) and a
# second call with the same SEEDS resumes it; the deploys run once the map exists. Session 20 ran seeds 3 and 4
# (CAL_S=440 and 450), each in one call: calibration 4.1 and 5.4 min on one H100 with 16 cores.
# TAG names the files (default gpu: polar-ant_gpu_sS.*), RES is where they go (default $OUT), SIMS and TP set
# --sims (8) and --train-parallel (4), and EXTRA adds calibrate flags (e.g. "--actions design --rollouts 1"),
# so that several arms can share the machine (session 23: runtime/mlp/scripts/polar_ant_gpu_ab.sh). DEPLOY_SEEDS
# (default "0 1 2") are the deploy seeds run here; DEPLOY_SEEDS="" leaves the deploys to another machine (a map
# deploys the same on the VM), docs/results/mlp/deploy_seeds.sh.
# usage (repo root): [CAL_S=480] [TAG=gpu] [RES=dir] [SIMS=8] [TP=4] [EXTRA=...] bash runtime/mlp/scripts/polar_ant_gpu.sh "SEEDS" EPOCHS [slopes]
SEEDS=${1:-0}; EP=${2:-400}; STEP=${3:-}; TAG=${TAG:-gpu}; RES=${RES:-$OUT}
. "$(dirname "$0")/gpu_env.sh"
# Session 20's runs (TAG gpu) kept their checkpoints in /tmp/pa itself.
W=/tmp/pa; [ "$TAG" = gpu ] || W=/tmp/pa/$TAG
mkdir -p $W $RES
(nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; nproc; python3 --version) > $RES/machine.txt 2>&1
if [ "$STEP" = slopes ] && [ -f .gpu/bin/bench_train.gz ]; then
  # The extrapolation slope (closed form vs the d_S backward passes) at PolarAnt's shape on CUDA.
  gunzip -c .gpu/bin/bench_train.gz > /tmp/bin/bench_train && chmod +x /tmp/bin/bench_train
  LD_PRELOAD=$TL/libtorch_cuda.so timeout 120 /tmp/bin/bench_train --shape 500,10,105,105,105,256 --device cuda --slopes \
    > $OUT/slopes_cuda.json 2> $OUT/slopes_cuda.err; cat $OUT/slopes_cuda.json; tail -c 300 $OUT/slopes_cuda.err
fi
for s in $SEEDS; do
  m=$W/polar-ant_${TAG}_s$s.map.json.gz
  if [ ! -s $m ]; then
    echo "seed $s $(date +%T)"
    LD_PRELOAD=$TL/libtorch_cuda.so timeout ${CAL_S:-480} /tmp/bin/lumos calibrate --task polar-ant --method mlp --seed $s --sims ${SIMS:-8} \
      --device cuda --ensemble 5 --branch-inputs auto --branch-outputs auto --branch-margin 1 --epochs $EP --final-epochs $EP --batch-sequences 25 --fast-loss --train-parallel ${TP:-4} ${EXTRA:-} \
      --checkpoint $W/s$s.ck $([ -f $W/s$s.ck ] && echo --resume $W/s$s.ck) --json \
      --out $m > $W/s$s.report.json 2>> $W/s$s.err
    echo "$TAG calibrate rc $? $(date +%T)"; tail -c 300 $W/s$s.err; ls $W/s$s.ck.nets 2>/dev/null | tr '\n' ' '; echo
  fi
  [ -s $m ] || continue
  cp $m $RES/ 2>/dev/null; cp $W/s$s.report.json $RES/polar-ant_${TAG}_s$s.report.json; cp $W/s$s.err $RES/polar-ant_${TAG}_s$s.calibrate.err
  for ds in ${DEPLOY_SEEDS-0 1 2}; do
    f=$RES/polar-ant_${TAG}_s$s.deploy_ds$ds.json
    timeout 100 /tmp/bin/lumos deploy --task polar-ant --undo $m --episodes 10 --worlds 10 --seed $ds \
      --wait polite --json > $f 2> $f.err
    python3 -c "import json;d=json.load(open('$f'));print('$TAG seed',$s,'ds',$ds,round(d['ratio_lifted_over_source'],3),{r['row']:round(r['return_mean']) for r in d['rows']})"
  done
done
