#!/bin/bash
# session 9: rotated-walker2d calibration seed 2 with --ridge twin (the default, bias penalised),
# the third calibration seed of the task the twin is weakest on; then five deploy seeds.
set -u
cd /work/main
B=runs/s9/lumos_cur
O=runs/s9/twin_rw2
mkdir -p $O
tag=rw2_2seq_s2
[ -f $O/$tag.calibrate.json ] || $B calibrate --task rotated-walker2d --rollouts 500 --horizon 90 --sequences 2 --source-rollouts 10000 --seed 2 --ridge twin --sims 2 --json --out $O/$tag.map.json > $O/$tag.calibrate.json 2> $O/$tag.calibrate.err
for s in 0 1 2 3 4; do
  [ -f $O/${tag}_seed$s.deploy.json ] || $B deploy --task rotated-walker2d --undo $O/$tag.map.json --episodes 50 --worlds 10 --seed $s --wait polite --json > $O/${tag}_seed$s.deploy.json 2> $O/${tag}_seed$s.deploy.err
done
# the plain fit of the same samples, for comparison
[ -f $O/${tag}_plain.calibrate.json ] || $B calibrate --task rotated-walker2d --rollouts 500 --horizon 90 --sequences 2 --source-rollouts 10000 --seed 2 --sims 2 --json --out $O/${tag}_plain.map.json > $O/${tag}_plain.calibrate.json 2> $O/${tag}_plain.calibrate.err
for s in 0 1 2 3 4; do
  [ -f $O/${tag}_plain_seed$s.deploy.json ] || $B deploy --task rotated-walker2d --undo $O/${tag}_plain.map.json --episodes 50 --worlds 10 --seed $s --wait polite --json > $O/${tag}_plain_seed$s.deploy.json 2> $O/${tag}_plain_seed$s.deploy.err
done
echo done > $O/DONE
