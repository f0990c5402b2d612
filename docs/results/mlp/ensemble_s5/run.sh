#!/usr/bin/env bash
# usage: run.sh TAG EPOCHS [extra calibrate flags...]
set -u
cd /work/wt-mlp
export PATH=$PWD/.venv/bin:$PATH
TAG=$1; EP=$2; shift 2
for s in 0 1 2; do
  nice target/release/lumos calibrate --task polar-halfcheetah --method mlp --seed $s --resume runs/ck/ck_s$s.bin --retrain \
     --epochs $EP --final-epochs $EP --device cpu --json --out runs/r1/${TAG}_s$s.map.json "$@" > runs/r1/${TAG}_s$s.report.json 2> runs/r1/${TAG}_s$s.err
  nice target/release/lumos deploy --task polar-halfcheetah --undo runs/r1/${TAG}_s$s.map.json --episodes 10 --worlds 10 --wait polite --json > runs/r1/${TAG}_s$s.deploy.json 2>/dev/null
  python3 -c "
import json; r=json.load(open('runs/r1/${TAG}_s$s.report.json')); d=json.load(open('runs/r1/${TAG}_s$s.deploy.json'))
l=[x for x in d['rows'] if x['row']=='lifted'][0]
print('$TAG', $s, 'ratio %.3f' % d['ratio_lifted_over_source'], 'lifted %.0f' % l['return_mean'], [round(v) for v in l['returns']], 'best', r['best'], 'verif rel %.4f' % r['verification']['relative_rms'], 'outside', r['verification_outside_box'])
" | tee -a runs/r1/summary.txt
done
