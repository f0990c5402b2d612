#!/usr/bin/env bash
# Session 5: residual MLP ensembles retrained from the paper-budget PolarHalfCheetah
# checkpoints (85,000 target samples each; nothing is sampled again but the 64 verification
# rollouts), deployed with the shipped 700k HalfCheetah policy.
# usage: run_ens.sh MEMBERS EPOCHS [SEEDS]   (checkpoints: CK_DIR, default runs/mlp_gpu)
set -u
cd "$(dirname "$0")/../../../.."
N=$1; EP=$2; SEEDS=${3:-"0 1 2"}; CK=${CK_DIR:-runs/mlp_gpu}
D=docs/results/mlp/ensemble_s5; W=runs/ens; mkdir -p $W
export PATH=$PWD/.venv/bin:$PATH
for s in $SEEDS; do
  tag=ens${N}_e${EP}_s$s
  target/release/lumos calibrate --task polar-halfcheetah --method mlp --seed $s --resume $CK/ck_s$s.bin --retrain \
    --epochs $EP --final-epochs $EP --ensemble $N --batch-sequences 25 --device cpu --json \
    --out $W/$tag.map.json > $D/polar-halfcheetah_$tag.report.json 2> $W/$tag.err || { echo "calibrate $tag failed"; tail -2 $W/$tag.err; continue; }
  target/release/lumos deploy --task polar-halfcheetah --undo $W/$tag.map.json --episodes 10 --worlds 10 --wait polite --json \
    > $D/polar-halfcheetah_$tag.deploy700k.json 2> /dev/null
  python3 -c "import json;r=json.load(open('$D/polar-halfcheetah_$tag.report.json'));d=json.load(open('$D/polar-halfcheetah_$tag.deploy700k.json'));print('$tag', round(d['ratio_lifted_over_source'],3), {x['row']:round(x['return_mean']) for x in d['rows']}, 'verif', round(r['verification']['relative_rms'],4), 'train_s', round(r['training_after_sampling_s']))"
done
