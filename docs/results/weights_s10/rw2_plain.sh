#!/bin/bash
# session 10: the uniform (plain least squares) maps of runs/s10/ck90 rw2, deployed as the noise maps
cd /work/main
O=docs/results/weights_s10
for c in 0 1 2 3; do
  for s in 0 1 2; do
    f=$O/rw2_90k_s${c}_plain_seed$s.deploy.json
    [ -f $f ] || runs/s10/lumos_wls2 deploy --task rotated-walker2d --undo runs/s10/ck90/rw2_s$c.map.json --episodes 50 --worlds 10 --seed $s --wait polite --json > $f 2>/dev/null
  done
done
