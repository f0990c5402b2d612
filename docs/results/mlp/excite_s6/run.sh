#!/usr/bin/env bash
# Session 6: PolarHalfCheetah with harder-driving random sequences (--actions extreme|mixed),
# otherwise the session-5 ensemble setting: paper budget (500 sequences x 10 rollouts x H 17 =
# 85,000 target samples), residual MLP, 5 members, 400 epochs, CPU; deployed with the shipped
# 700k HalfCheetah policy, 10 episodes x 10 worlds.
# usage: run.sh PLAN [SEEDS] [MEMBERS] [EPOCHS]
set -u
cd "$(dirname "$0")/../../../.."
PLAN=$1; SEEDS=${2:-"0 1 2"}; N=${3:-5}; EP=${4:-400}
D=docs/results/mlp/excite_s6; W=runs/excite; mkdir -p $W
export PATH=$PWD/.venv/bin:$PATH
for s in $SEEDS; do
  tag=${PLAN}_ens${N}_e${EP}_s$s
  target/release/lumos calibrate --task polar-halfcheetah --method mlp --seed $s --actions $PLAN \
    --epochs $EP --final-epochs $EP --ensemble $N --batch-sequences 25 --device cpu --json \
    --out $W/$tag.map.json > $D/polar-halfcheetah_$tag.report.json 2> $W/$tag.err || { echo "calibrate $tag failed"; tail -2 $W/$tag.err; continue; }
  cp $W/$tag.map.json $D/polar-halfcheetah_$tag.map.json
  target/release/lumos deploy --task polar-halfcheetah --undo $W/$tag.map.json --episodes 10 --worlds 10 --wait polite --json \
    > $D/polar-halfcheetah_$tag.deploy700k.json 2> /dev/null
  python3 -c "import json;r=json.load(open('$D/polar-halfcheetah_$tag.report.json'));d=json.load(open('$D/polar-halfcheetah_$tag.deploy700k.json'));print('$tag', r['target_samples'], round(d['ratio_lifted_over_source'],3), {x['row']:round(x['return_mean']) for x in d['rows']}, 'verif', round(r['verification']['relative_rms'],4), 'outside', r.get('verification_outside_box'), 'train_s', round(r['training_after_sampling_s']))" | tee -a $D/summary.txt
done
