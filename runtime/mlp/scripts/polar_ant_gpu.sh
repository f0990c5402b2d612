#!/bin/bash
# Device run (not yet run: the device refused every start in sessions 12-19): PolarAnt LUMOS at the
# paper budget on CUDA with 8 simulator processes, then lumos deploy of each map. Flags as session 13's
# best PolarHalfCheetah recipe: the branch's inputs and outputs chosen from the data (one-standard-error rule).
# Payload, carried as the ignored folder .gpu/: .gpu/w/*.whl (mujoco 4.0.1, mujoco-core, iceoryx2 0.10.0,
# gymnasium 1.4.0 and their pure deps, cp312 manylinux wheels) and .gpu/bin/lumos.gz (the stripped
# release binary, gzip). The wheels: python3 -m pip download -q --no-deps --only-binary=:all:
#   --python-version 3.12 --implementation cp --platform manylinux_2_34_x86_64 --platform manylinux_2_28_x86_64
#   --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d .gpu/w
#   mujoco==4.0.1 mujoco-core==4.0.1 iceoryx2==0.10.0 glfw pyopengl etils gymnasium==1.4.0 farama-notifications
#   cloudpickle typing-extensions. Session 19: the VM recipe's --fast-loss and --train-parallel 4, gzip maps, three
#   deploy seeds as docs/results/mlp/deploy_seeds.sh does. Run from the repo root: bash runtime/mlp/scripts/polar_ant_gpu.sh "SEEDS" EPOCHS
SEEDS=${1:-0}; EP=${2:-400}
export PYTHONNOUSERSITE=1
mkdir -p /tmp/site /tmp/bin
python3 -m pip install -q --no-deps --target /tmp/site .gpu/w/*.whl > /tmp/pip.log 2>&1
export PYTHONPATH=/tmp/site
TL=$(python3 -c 'import torch,os;print(os.path.dirname(torch.__file__))')/lib
export LD_LIBRARY_PATH=$TL
gunzip -c .gpu/bin/lumos.gz > /tmp/bin/lumos && chmod +x /tmp/bin/lumos
(nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; nproc; python3 --version) > $OUT/machine.txt 2>&1
for s in $SEEDS; do
  echo "seed $s $(date +%T)"
  LD_PRELOAD=$TL/libtorch_cuda.so timeout 420 /tmp/bin/lumos calibrate --task polar-ant --method mlp --seed $s --sims 8 \
    --device cuda --ensemble 5 --branch-inputs auto --branch-outputs auto --branch-margin 1 --epochs $EP --final-epochs $EP --batch-sequences 25 --fast-loss --train-parallel 4 --json \
    --out $OUT/polar-ant_auto_s$s.map.json.gz > $OUT/polar-ant_auto_s$s.report.json 2> $OUT/polar-ant_auto_s$s.err
  echo "calibrate rc $? $(date +%T)"; tail -c 300 $OUT/polar-ant_auto_s$s.err
  for ds in 0 1 2; do
    timeout 100 /tmp/bin/lumos deploy --task polar-ant --undo $OUT/polar-ant_auto_s$s.map.json.gz --episodes 10 --worlds 10 --seed $ds \
      --wait polite --json > $OUT/polar-ant_auto_s$s.deploy_ds$ds.json 2> $OUT/polar-ant_auto_s$s.deploy_ds$ds.err
    python3 -c "import json;d=json.load(open('$OUT/polar-ant_auto_s$s.deploy_ds$ds.json'));print('seed',$s,'ds',$ds,round(d['ratio_lifted_over_source'],3),{r['row']:round(r['return_mean']) for r in d['rows']})"
  done
done
