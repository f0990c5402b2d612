#!/bin/bash
# session 9: rotated-walker2d at twice the paper's target budget (2 sequences x 1000 rollouts
# x 90 steps = 180k), --ridge twin, calibration seeds 1 and 2; deploy seeds 0-2.
set -u
cd /work/main
B=runs/s9/lumos_cur2
O=runs/s9/rw2_180k
mkdir -p $O
for c in ${SEEDS:-1 2}; do
  tag=rw2_2x1000_s$c
  [ -f $O/$tag.calibrate.json ] || $B calibrate --task rotated-walker2d --rollouts 1000 --horizon 90 --sequences 2 --source-rollouts 10000 --seed $c --ridge twin --sims 2 --json --out $O/$tag.map.json > $O/$tag.calibrate.json 2> $O/$tag.calibrate.err
  for s in 0 1 2; do
    [ -f $O/${tag}_seed$s.deploy.json ] || $B deploy --task rotated-walker2d --undo $O/$tag.map.json --episodes 50 --worlds 10 --seed $s --wait polite --json > $O/${tag}_seed$s.deploy.json 2> $O/${tag}_seed$s.deploy.err
  done
done
echo done > $O/DONE
