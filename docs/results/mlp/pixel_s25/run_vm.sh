#!/bin/bash
# PixelCartPole LUMOS on the 2-core VM (OSMesa frames, CPU training): one arm, then lumos deploy on deploy
# seeds 0-2 (10 episodes each). usage (repo root): run_vm.sh TAG SEED CALIBRATE-FLAGS...
# e.g. run_vm.sh random_h5 0 --actions random --horizon 5 --sequences 200 --rollouts 25 --epochs 2000
set -u
cd "$(dirname "$0")/../../../.."; export PATH=$PWD/.venv/bin:$PATH
BIN=${LUMOS:-target/release/lumos}; OUT=${OUT_DIR:-runs/pixel_s25}; mkdir -p $OUT
TAG=$1; S=$2; shift 2; tag=${TAG}_s$S
nice $BIN calibrate --task pixelcartpole --method mlp --seed $S --source-rollouts 20 --device cpu --sims 1 "$@" \
  --json --out $OUT/$tag.map.json.gz > $OUT/$tag.report.json 2> $OUT/$tag.err || { tail -3 $OUT/$tag.err; exit 1; }
for ds in ${DEPLOY_SEEDS-0 1 2}; do
  nice $BIN deploy --task pixelcartpole --undo $OUT/$tag.map.json.gz --episodes 10 --worlds 10 --seed $ds --wait polite \
    --json > $OUT/$tag.deploy_ds$ds.json 2> $OUT/$tag.deploy_ds$ds.err
  python3 -c "import json;r=json.load(open('$OUT/$tag.report.json'));d=json.load(open('$OUT/$tag.deploy_ds$ds.json'));print('$tag ds $ds', r['target_samples'], round(d['ratio_lifted_over_source'],3), {x['row']:round(x['return_mean']) for x in d['rows']}, 'train_s', round(r['training_after_sampling_s']), 'sampling_s', round(r['sampling_s']))"
done
