#!/usr/bin/env bash
# Session 5: PolarHalfCheetah LUMOS with source-anchored sequences (the source policy's own
# open-loop actions) instead of the paper's random ones, same budget (500 sequences x 10
# target rollouts x 17 steps = 85,000 target samples), residual MLP, deployed with the 700k
# policy. usage: run_source_anchored.sh [MEMBERS] [EPOCHS] [SEEDS]
set -u
cd "$(dirname "$0")/../../../.."
N=${1:-1}; EP=${2:-400}; SEEDS=${3:-"0 1 2"}
D=docs/results/mlp/ensemble_s5; W=runs/ens; mkdir -p $W
export PATH=$PWD/.venv/bin:$PATH
for s in $SEEDS; do
  tag=src_ens${N}_e${EP}_s$s
  target/release/lumos calibrate --task polar-halfcheetah --method mlp --actions source --seed $s \
    --epochs $EP --final-epochs $EP --ensemble $N --batch-sequences 25 --device cpu --json \
    --out $W/$tag.map.json > $D/polar-halfcheetah_$tag.report.json 2> $W/$tag.err || { echo "calibrate $tag failed"; tail -2 $W/$tag.err; continue; }
  target/release/lumos deploy --task polar-halfcheetah --undo $W/$tag.map.json --episodes 10 --worlds 10 --wait polite --json \
    > $D/polar-halfcheetah_$tag.deploy700k.json 2> /dev/null
  python3 -c "import json;r=json.load(open('$D/polar-halfcheetah_$tag.report.json'));d=json.load(open('$D/polar-halfcheetah_$tag.deploy700k.json'));print('$tag', r['target_samples'], round(d['ratio_lifted_over_source'],3), {x['row']:round(x['return_mean']) for x in d['rows']}, 'verif', round(r['verification']['relative_rms'],4), 'train_s', round(r['training_after_sampling_s']))"
done
