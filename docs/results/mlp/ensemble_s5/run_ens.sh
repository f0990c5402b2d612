#!/usr/bin/env bash
# Session 5: PolarHalfCheetah residual MLP maps deployed with the shipped 700k HalfCheetah
# policy. By default they are retrained (--retrain) from the paper-budget checkpoints
# (85,000 target samples each; nothing is sampled again but the 64 verification rollouts).
# With ACTIONS=source a fresh calibration at the same budget uses source-anchored sequences.
# usage: [ACTIONS=source] [LUMOS_BIN=...] run_ens.sh MEMBERS EPOCHS [SEEDS]   (checkpoints: CK_DIR, default runs/mlp_gpu)
set -u
cd "$(dirname "$0")/../../../.."
N=$1; EP=$2; SEEDS=${3:-"0 1 2"}; CK=${CK_DIR:-runs/mlp_gpu}; ACTIONS=${ACTIONS:-}
D=docs/results/mlp/ensemble_s5; W=runs/ens; mkdir -p $W
export PATH=$PWD/.venv/bin:$PATH; BIN=${LUMOS_BIN:-target/release/lumos}
for s in $SEEDS; do
  if [ "$ACTIONS" = source ]; then tag=src_ens${N}_e${EP}_s$s; data="--actions source"
  else tag=ens${N}_e${EP}_s$s; data="--resume $CK/ck_s$s.bin --retrain"; fi
  $BIN calibrate --task polar-halfcheetah --method mlp --seed $s $data \
    --epochs $EP --final-epochs $EP --ensemble $N --batch-sequences 25 --device cpu --json \
    --out $W/$tag.map.json > $D/polar-halfcheetah_$tag.report.json 2> $W/$tag.err || { echo "calibrate $tag failed"; tail -2 $W/$tag.err; continue; }
  $BIN deploy --task polar-halfcheetah --undo $W/$tag.map.json --episodes 10 --worlds 10 --wait polite --json \
    > $D/polar-halfcheetah_$tag.deploy700k.json 2> /dev/null
  python3 -c "import json;r=json.load(open('$D/polar-halfcheetah_$tag.report.json'));d=json.load(open('$D/polar-halfcheetah_$tag.deploy700k.json'));print('$tag', r['target_samples'], round(d['ratio_lifted_over_source'],3), {x['row']:round(x['return_mean']) for x in d['rows']}, 'verif', round(r['verification']['relative_rms'],4), 'train_s', round(r['training_after_sampling_s']))"
done
