#!/bin/bash
cd /work/main
O=runs/s10/wls
for c in 0 1 2; do
  r=""
  for s in 0 1 2; do
    f=$O/rhc_90k_s${c}_plain_seed$s.deploy.json
    [ -f $f ] || runs/s10/lumos_wls deploy --task rotated-halfcheetah --undo runs/s10/ck90/rhc_s$c.map.json --episodes 50 --worlds 10 --seed $s --wait polite --json > $f 2>/dev/null
    r="$r $(python3 -c "import json;print(round(json.load(open('$f'))['ratio_lifted_over_source'],3))")"
  done
  echo "rhc_90k_s${c}_plain err $(python3 -c "import json;print(round(json.load(open('runs/s10/ck90/rhc_s$c.calibrate.json'))['undo_error_max'],3))") ratios $r mean $(python3 -c "print(round(sum(map(float,'$r'.split()))/3,3))")"
done
