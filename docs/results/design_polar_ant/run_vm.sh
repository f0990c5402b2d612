#!/bin/bash
# PolarAnt LUMOS arms on the 2-core VM, one after another (session 24, issue 9 on a Polar task): the GPU recipe's
# flags (runtime/mlp/scripts/polar_ant_gpu.sh) on the CPU, with one libtorch thread per network, two networks at a
# time and --sims 2; each map is then deployed on deploy seeds 0-2 (docs/results/mlp/deploy_seeds.sh). An arm is
# "TAG:SEED:FLAGS"; a stopped arm resumes from its checkpoint (kept in runs/design_polar_ant/).
# usage (repo root): [LUMOS_BIN=...] [OUT=dir] bash docs/results/design_polar_ant/run_vm.sh "q100_source:1:--sequences 100 --rollouts 1 --actions source" ...
set -u
cd "$(dirname "$0")/../../.."
export LIBTORCH_USE_PYTORCH=1 PATH=$PWD/.venv/bin:$PATH
BIN=${LUMOS_BIN:-target/release/lumos}; R=${OUT:-docs/results/design_polar_ant}; W=runs/design_polar_ant; mkdir -p $R $W
for arm in "$@"; do
  tag=${arm%%:*}; rest=${arm#*:}; s=${rest%%:*}; flags=${rest#*:}
  f=$R/polar-ant_${tag}_s$s
  if [ ! -s $f.map.json.gz ]; then
    echo "$tag s$s start $(date +%T)"
    $BIN calibrate --task polar-ant --method mlp --seed $s --sims 2 --device cpu --ensemble 5 \
      --branch-inputs auto --branch-outputs auto --branch-margin 1 --epochs 400 --final-epochs 400 --batch-sequences 25 \
      --fast-loss --train-threads 1 --head-threads 2 --train-parallel 2 $flags \
      --checkpoint $W/${tag}_s$s.ck $([ -f $W/${tag}_s$s.ck ] && echo --resume $W/${tag}_s$s.ck) \
      --json --out $f.map.json.gz > $f.report.json 2> $W/${tag}_s$s.err
    echo "$tag s$s calibrate rc $? $(date +%T)"
  fi
  [ -s $f.map.json.gz ] && LUMOS_BIN=$BIN bash docs/results/mlp/deploy_seeds.sh polar-ant $f $W/${tag}_s${s}_deploy.err
done
