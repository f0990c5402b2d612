#!/usr/bin/env bash
# Session 5: the helper's ensemble maps (ens3: 3 members; ens5: 5) were deployed with the old
# 900k HalfCheetah policy; this redeploys them with the shipped 700k policy (the policy of
# docs/MLP.md's residual table), same command as there.
set -u
cd "$(dirname "$0")/../../../.."
D=docs/results/mlp/ensemble_s5; M=${MAPS:-/work/wt-mlp/runs/r1}
export PATH=$PWD/.venv/bin:$PATH
for t in ${TAGS:-ens5 ens3}; do for s in 0 1 2; do
  target/release/lumos deploy --task polar-halfcheetah --undo $M/${t}_s$s.map.json --episodes 10 --worlds 10 --wait polite --json \
    > $D/polar-halfcheetah_${t}_s$s.deploy700k.json 2>/dev/null
  python3 -c "import json;d=json.load(open('$D/polar-halfcheetah_${t}_s$s.deploy700k.json'));print('$t',$s,round(d['ratio_lifted_over_source'],3),{r['row']:round(r['return_mean']) for r in d['rows']})"
done; done
