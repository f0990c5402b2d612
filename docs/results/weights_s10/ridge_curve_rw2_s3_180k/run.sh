#!/bin/bash
# session 10: rotated-walker2d at 180k (2 x 1000 x 90), calibration seeds 3 and 0: the target's
# own ridge curve (refits of the same checkpointed samples, deployed 50 episodes on deploy
# seeds 0-2) beside the twin's choice. Verification only: the deploys spend target episodes.
set -u
cd /work/main
export PATH=$PWD/.venv/bin:$PATH
B=runs/s10/lumos_se
O=runs/s10/rw2_ridge
mkdir -p $O
while pgrep -f se_rhc.sh > /dev/null; do sleep 10; done
for c in ${SEEDS:-3 0}; do
  ck=$O/s$c.ck.json
  [ -f $O/s${c}_r0.calibrate.json ] || $B calibrate --task rotated-walker2d --rollouts 1000 --horizon 90 --sequences 2 --source-rollouts 10000 --seed $c --sims 2 --checkpoint $ck --json --out $O/s${c}_r0.map.json > $O/s${c}_r0.calibrate.json 2> $O/s${c}_r0.calibrate.err
  for r in ${RIDGES:-0 0.01 0.03 0.1 0.3 1 3 10}; do
    tag=s${c}_r$r
    [ -f $O/$tag.calibrate.json ] || $B calibrate --task rotated-walker2d --rollouts 1000 --horizon 90 --sequences 2 --source-rollouts 10000 --seed $c --sims 2 --resume $ck --checkpoint $O/scratch.ck.json --ridge $r --json --out $O/$tag.map.json > $O/$tag.calibrate.json 2> $O/$tag.calibrate.err
    for s in 0 1 2; do
      [ -f $O/${tag}_seed$s.deploy.json ] || $B deploy --task rotated-walker2d --undo $O/$tag.map.json --episodes 50 --worlds 10 --seed $s --wait polite --json > $O/${tag}_seed$s.deploy.json 2> $O/${tag}_seed$s.deploy.err
    done
    python3 -c "
import json
r=json.load(open('$O/$tag.calibrate.json'));d=[json.load(open(f'$O/${tag}_seed{s}.deploy.json'))['ratio_lifted_over_source'] for s in range(3)]
print('$tag', 'err', round(r['undo_error_max'],3), 'ratios', [round(x,3) for x in d], 'mean', round(sum(d)/3,3), flush=True)"
  done
done
echo done > $O/DONE
