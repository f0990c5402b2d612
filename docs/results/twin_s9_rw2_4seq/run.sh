#!/bin/bash
# session 9: rotated-walker2d at the same 90k target samples spread over 4 sequences
# (4 x 250 rollouts x 90 steps) instead of 2 x 500, --ridge twin, the two calibration seeds
# where the 2-sequence recipe falls short (1, 2); deploy seeds 0-2.
set -u
cd /work/main
B=runs/s9/lumos_cur2
O=runs/s9/rw2_4seq
mkdir -p $O
for c in 1 2; do
  tag=rw2_4seq_s$c
  [ -f $O/$tag.calibrate.json ] || $B calibrate --task rotated-walker2d --rollouts 250 --horizon 90 --sequences 4 --source-rollouts 5000 --seed $c --ridge twin --sims 2 --json --out $O/$tag.map.json > $O/$tag.calibrate.json 2> $O/$tag.calibrate.err
  for s in 0 1 2; do
    [ -f $O/${tag}_seed$s.deploy.json ] || $B deploy --task rotated-walker2d --undo $O/$tag.map.json --episodes 50 --worlds 10 --seed $s --wait polite --json > $O/${tag}_seed$s.deploy.json 2> $O/${tag}_seed$s.deploy.err
  done
done
echo done > $O/DONE
