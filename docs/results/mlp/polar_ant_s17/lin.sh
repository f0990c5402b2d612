#!/usr/bin/env bash
# Session 17: LUMOS-LIN on PolarAnt with the same plan as the LUMOS runs beside it (500 random sequences x 10
# target rollouts x H = 105 = 525,000 target samples, 3 source rollouts per sequence), with the default fit and
# with the Ants' fit (--weights noise --ridge twin, docs/CALIBRATION.md). Deploys as run.sh's.
# usage: [LUMOS_BIN=...] lin.sh "SEEDS"
set -u
cd "$(dirname "$0")/../../../.."
SEEDS=$1; D=docs/results/mlp/polar_ant_s17; W=runs/polar_ant_s17; mkdir -p $W
export PATH=$PWD/.venv/bin:$PATH; BIN=${LUMOS_BIN:-target/release/lumos}
for s in $SEEDS; do
  for v in "lin:" "lin_noise_twin:--weights noise --ridge twin"; do
    tag=${v%%:*}; flags=${v#*:}
    f=$D/polar-ant_${tag}_s$s
    [ -s $f.report.json ] || $BIN calibrate --task polar-ant --method lin --seed $s --sequences 500 --rollouts 10 \
        --source-rollouts 3 --horizon 105 $flags --json --out $f.map.json > $f.report.json 2> $W/${tag}_s$s.err \
      || { echo "calibrate $tag seed $s failed: $(tail -1 $W/${tag}_s$s.err)"; rm -f $f.report.json; continue; }
    bash docs/results/mlp/deploy_seeds.sh polar-ant $f $W/${tag}_s${s}_deploy.err
  done
done
