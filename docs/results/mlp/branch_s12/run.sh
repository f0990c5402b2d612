#!/usr/bin/env bash
# Session 12: PolarHalfCheetah LUMOS at the paper's budget (85,000 target samples) with the
# residual network's branch restricted (--branch-inputs) and optionally the debiased loss.
# Maps, reports and deploys land beside this script. Each map is deployed with the shipped 700k policy on deploy seeds 0, 1, 2 (10 episodes each).
# usage: [LUMOS_BIN=...] [OUT_DIR=docs/results/mlp/...] [ENSEMBLE=5] run.sh TAG "SEEDS" CALIBRATE-FLAGS...
#   (OUT_DIR defaults to this folder; session 13 wrote to docs/results/mlp/weights_s13)
#   run.sh auto "0 1 2" --branch-inputs auto
#   run.sh auto_debias "0 1 2" --branch-inputs auto --debias
set -u
cd "$(dirname "$0")/../../../.."
TAG=$1; SEEDS=$2; shift 2
D=${OUT_DIR:-docs/results/mlp/branch_s12}; W=runs/$(basename $D); mkdir -p $D; mkdir -p $W
export PATH=$PWD/.venv/bin:$PATH; BIN=${LUMOS_BIN:-target/release/lumos}
for s in $SEEDS; do
  f=$D/polar-halfcheetah_${TAG}_s$s
  [ -s $f.report.json ] || $BIN calibrate --task polar-halfcheetah --method mlp --seed $s --epochs 400 --final-epochs 400 \
      --ensemble ${ENSEMBLE:-5} --batch-sequences 25 --device cpu "$@" --json --out $f.map.json > $f.report.json 2> $W/${TAG}_s$s.err \
    || { echo "calibrate $TAG seed $s failed: $(tail -1 $W/${TAG}_s$s.err)"; rm -f $f.report.json; continue; }
  bash docs/results/mlp/deploy_seeds.sh polar-halfcheetah $f
done
