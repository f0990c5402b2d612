#!/bin/bash
# session 10: --weights noise [+ --ridge twin] refits of the 90k checkpoints (runs/s10/ck90), deployed 50 eps x seeds 0-2
cd /work/main
export PATH=$PWD/.venv/bin:$PATH
B=runs/s10/lumos_wls; O=runs/s10/wls; P=${P:-rw2}; TASK=${TASK:-rotated-walker2d}
for c in ${SEEDS:-0 1 2 3}; do
  for v in ${VARIANTS:-noise noise_twin}; do
    tag=${P}_90k_s${c}_$v
    extra="--weights noise"; [ $v = noise_twin ] && extra="--weights noise --ridge twin"; [ $v = twin ] && extra="--ridge twin"
    [ -f $O/$tag.calibrate.json ] || $B calibrate --task $TASK --rollouts 500 --horizon 90 --sequences 2 --source-rollouts 10000 --seed $c --sims 2 --resume runs/s10/ck90/${P}_s$c.ck.json --checkpoint /tmp/scr_$P.ck.json $extra --json --out $O/$tag.map.json > $O/$tag.calibrate.json 2> $O/$tag.calibrate.err || { echo "$tag calibrate failed: $(tail -1 $O/$tag.calibrate.err)"; continue; }
    r=""
    for s in 0 1 2; do
      [ -f $O/${tag}_seed$s.deploy.json ] || $B deploy --task $TASK --undo $O/$tag.map.json --episodes 50 --worlds 10 --seed $s --wait polite --json > $O/${tag}_seed$s.deploy.json 2> $O/${tag}_seed$s.deploy.err
      r="$r $(python3 -c "import json;print(round(json.load(open('$O/${tag}_seed$s.deploy.json'))['ratio_lifted_over_source'],3))")"
    done
    echo "$tag ridge $(python3 -c "import json;r=json.load(open('$O/$tag.calibrate.json'));print(round(r['ridge'],4), 'err', round(r['undo_error_max'],3))") ratios $r mean $(python3 -c "print(round(sum(map(float,'$r'.split()))/3,3))")"
  done
done
