#!/bin/bash
# Device run of PolarHalfCheetah LUMOS at the paper budget (85,000 target samples) on CUDA with 8 simulator
# processes, with session 13's recipe auto_out_m1 (docs/results/mlp/branch_s12/run.sh with
# --branch-inputs auto --branch-outputs auto --branch-margin 1), then lumos deploy on deploy seeds 0-2.
# Payload .gpu/ as runtime/mlp/scripts/polar_ant_gpu.sh describes.
# Without --fast-loss a seed ran past 240 s (session 20), so pass EXTRA="--fast-loss --train-parallel 4".
# usage (repo root): [CAL_S=240] [EXTRA="more calibrate flags"] bash runtime/mlp/scripts/polar_halfcheetah_gpu.sh "SEEDS"
SEEDS=${1:-3}
. "$(dirname "$0")/gpu_env.sh"
mkdir -p /tmp/phc
for s in $SEEDS; do
  m=$OUT/polar-halfcheetah_gpu_s$s.map.json.gz
  echo "seed $s $(date +%T)"
  LD_PRELOAD=$TL/libtorch_cuda.so timeout ${CAL_S:-240} /tmp/bin/lumos calibrate --task polar-halfcheetah --method mlp --seed $s --sims 8 \
    --device cuda --ensemble 5 --branch-inputs auto --branch-outputs auto --branch-margin 1 --epochs 400 --final-epochs 400 --batch-sequences 25 ${EXTRA:-} \
    --json --out $m > $OUT/polar-halfcheetah_gpu_s$s.report.json 2> /tmp/phc/s$s.err
  echo "calibrate rc $? $(date +%T)"; tail -c 300 /tmp/phc/s$s.err
  for ds in 0 1 2; do
    f=/tmp/phc/s$s.deploy_ds$ds.json
    timeout 60 /tmp/bin/lumos deploy --task polar-halfcheetah --undo $m --episodes 10 --worlds 10 --seed $ds --wait polite --json > $f 2> $f.err
    python3 -c "import json;d=json.load(open('$f'));print('seed',$s,'ds',$ds,round(d['ratio_lifted_over_source'],3),{r['row']:round(r['return_mean']) for r in d['rows']})"
  done
  python3 -c "import json,sys;json.dump({str(ds):json.load(open(f'/tmp/phc/s$s.deploy_ds{ds}.json')) for ds in (0,1,2)},open('$OUT/polar-halfcheetah_gpu_s$s.deploys.json','w'))"
done
