# PixelCartPole LUMOS (source-anchored sequences, the paper settings but for the budget), one seed. usage: run.sh SEED SEQUENCES ROLLOUTS EPOCHS
set -u
cd "$(dirname "$0")/../../../.."; mkdir -p runs/pixel; export PATH=$PWD/.venv/bin:$PATH
S=${1:-0}; Q=${2:-100}; R=${3:-100}; EP=${4:-2000}
tag=q${Q}_r${R}_e${EP}_s$S
nice target/release/lumos calibrate --task pixelcartpole --method mlp --seed $S --sequences $Q --rollouts $R --source-rollouts 20 \
  --epochs $EP --device cpu --json --out runs/pixel/$tag.map.json > runs/pixel/$tag.report.json 2> runs/pixel/$tag.err || { tail -3 runs/pixel/$tag.err; exit 1; }
nice target/release/lumos deploy --task pixelcartpole --undo runs/pixel/$tag.map.json --episodes 10 --worlds 10 --wait polite --json > runs/pixel/$tag.deploy.json 2> runs/pixel/$tag.deploy.err
python3 -c "import json;r=json.load(open('runs/pixel/$tag.report.json'));d=json.load(open('runs/pixel/$tag.deploy.json'));print('$tag', r['target_samples'], round(d['ratio_lifted_over_source'],3), {x['row']:round(x['return_mean']) for x in d['rows']}, 'train_s', round(r['training_after_sampling_s']), 'sampling_s', round(r['sampling_s']))"
