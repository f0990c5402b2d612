#!/bin/bash
# session 10: rotated-walker2d at the paper budget (2 x 500 x 90 = 90k), checkpoints kept for numpy refits
cd /work/main
export PATH=$PWD/.venv/bin:$PATH
B=runs/s10/lumos_se; O=runs/s10/ck90; mkdir -p $O
for c in ${SEEDS:-0 1 2 3}; do
  [ -f $O/${P:-rw2}_s$c.calibrate.json ] || $B calibrate --task ${TASK:-rotated-walker2d} --rollouts 500 --horizon 90 --sequences 2 --source-rollouts 10000 --seed $c --sims 2 --checkpoint $O/${P:-rw2}_s$c.ck.json --json --out $O/${P:-rw2}_s$c.map.json > $O/${P:-rw2}_s$c.calibrate.json 2> $O/${P:-rw2}_s$c.calibrate.err
  echo "seed $c done"
done
