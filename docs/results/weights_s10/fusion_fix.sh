#!/bin/bash
# session 10: the fusion tasks' --weights noise refits with the row-space fix (build bee93ae),
# from the checkpoints of tasks_noise.sh (same samples), deploy 50 episodes, deploy seed 0.
cd /work/main
export PATH=$PWD/.venv/bin:$PATH
B=runs/s10/lumos_wls2; O=runs/s10/tasks
refit() {
  tag=$1; task=$2; shift 2
  [ -f $O/${tag}_noise2.calibrate.json ] || $B calibrate --task $task "$@" --seed 0 --sims 2 --weights noise --resume $O/$tag.ck.json --checkpoint /tmp/scr_f.ck.json --json --out $O/${tag}_noise2.map.json > $O/${tag}_noise2.calibrate.json 2> $O/${tag}_noise2.calibrate.err
  [ -f $O/${tag}_noise2.deploy.json ] || $B deploy --task $task --undo $O/${tag}_noise2.map.json --episodes 50 --worlds 10 --seed 0 --wait polite --json > $O/${tag}_noise2.deploy.json 2> $O/${tag}_noise2.deploy.err
  echo "$tag noise2 err $(python3 -c "import json;r=json.load(open('$O/${tag}_noise2.calibrate.json'));print(round(r['undo_error_max'],3), 'fit_s', round(r['fit_s'],3), 'samples', r['target_samples'], 'resumed', r['resumed_from'] is not None)") ratio $(python3 -c "import json;print(round(json.load(open('$O/${tag}_noise2.deploy.json'))['ratio_lifted_over_source'],3))")"
}
refit fhc fusion-halfcheetah --rollouts 2500 --horizon 171 --sequences 2 --source-rollouts 5000
refit fw2 fusion-walker2d --rollouts 2500 --horizon 171 --sequences 2 --source-rollouts 5000
refit fsw fusion-swimmer --rollouts 5000
while [ ! -f $O/DONE ]; do sleep 10; done
refit fant fusion-ant --horizon 212 --sequences 2 --rollouts 1000 --source-rollouts 2000
echo done > $O/DONE2
