#!/bin/bash
# session 9: --ridge twin --free-bias on the offset tasks (rotated-walker2d seeds 1 and 0,
# rotated-halfcheetah, rotated-swimmer); one calibration then deploys, one after another.
set -u
cd /work/main
B=runs/s9/lumos_fb
O=runs/s9/fb
mkdir -p $O
cal() { # tag task flags...
  local tag=$1 task=$2; shift 2
  [ -f $O/$tag.calibrate.json ] || $B calibrate --task $task "$@" --ridge twin --free-bias --sims 2 --json --out $O/$tag.map.json > $O/$tag.calibrate.json 2> $O/$tag.calibrate.err
}
dep() { # tag task seed
  [ -f $O/$1_seed$3.deploy.json ] || $B deploy --task $2 --undo $O/$1.map.json --episodes 50 --worlds 10 --seed $3 --wait polite --json > $O/$1_seed$3.deploy.json 2> $O/$1_seed$3.deploy.err
}
cal rw2_2seq_s1 rotated-walker2d --rollouts 500 --horizon 90 --sequences 2 --source-rollouts 10000 --seed 1
for s in 0 1 2 3 4; do dep rw2_2seq_s1 rotated-walker2d $s; done
cal rw2_2seq_s0 rotated-walker2d --rollouts 500 --horizon 90 --sequences 2 --source-rollouts 10000 --seed 0
for s in 0 1 2 3 4; do dep rw2_2seq_s0 rotated-walker2d $s; done
cal rhc_2seq_s0 rotated-halfcheetah --rollouts 500 --horizon 90 --sequences 2 --source-rollouts 10000 --seed 0
for s in 0 1 2; do dep rhc_2seq_s0 rotated-halfcheetah $s; done
cal rsw_paper_s0 rotated-swimmer --rollouts 5000 --seed 0
dep rsw_paper_s0 rotated-swimmer 0
echo done > $O/DONE
