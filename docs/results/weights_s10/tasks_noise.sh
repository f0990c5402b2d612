#!/bin/bash
# session 10: --weights noise vs uniform on the same samples (paper-budget recipes of docs/results/twin_s8),
# calibration seed 0, deploy 50 episodes x 10 worlds, deploy seed 0.
cd /work/main
export PATH=$PWD/.venv/bin:$PATH
B=runs/s10/lumos_wls; O=runs/s10/tasks; mkdir -p $O
run() {
  tag=$1; task=$2; shift 2
  [ -f $O/${tag}_noise.calibrate.json ] || $B calibrate --task $task "$@" --seed 0 --sims 2 --weights noise --checkpoint $O/$tag.ck.json --json --out $O/${tag}_noise.map.json > $O/${tag}_noise.calibrate.json 2> $O/${tag}_noise.calibrate.err
  [ -f $O/${tag}_uniform.calibrate.json ] || $B calibrate --task $task "$@" --seed 0 --sims 2 --resume $O/$tag.ck.json --checkpoint /tmp/scr_t.ck.json --json --out $O/${tag}_uniform.map.json > $O/${tag}_uniform.calibrate.json 2> $O/${tag}_uniform.calibrate.err
  for w in noise uniform; do
    [ -f $O/${tag}_$w.deploy.json ] || $B deploy --task $task --undo $O/${tag}_$w.map.json --episodes 50 --worlds 10 --seed 0 --wait polite --json > $O/${tag}_$w.deploy.json 2> $O/${tag}_$w.deploy.err
    echo "$tag $w err $(python3 -c "import json;r=json.load(open('$O/${tag}_$w.calibrate.json'));print(round(r['undo_error_max'],3), 'fit_s', round(r['fit_s'],3), 'samples', r['target_samples'])") ratio $(python3 -c "import json;print(round(json.load(open('$O/${tag}_$w.deploy.json'))['ratio_lifted_over_source'],3))")"
  done
}
run fhc fusion-halfcheetah --rollouts 2500 --horizon 171 --sequences 2 --source-rollouts 5000
run rant rotated-ant --horizon 106 --rollouts 5000 --source-rollouts 2000
run fw2 fusion-walker2d --rollouts 2500 --horizon 171 --sequences 2 --source-rollouts 5000
run rsw rotated-swimmer --rollouts 5000
run fsw fusion-swimmer --rollouts 5000
run fant fusion-ant --horizon 212 --sequences 2 --rollouts 1000 --source-rollouts 2000
echo done > $O/DONE
