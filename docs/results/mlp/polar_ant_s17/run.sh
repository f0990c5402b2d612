#!/usr/bin/env bash
# Session 17: PolarAnt LUMOS on this 2-core CPU VM at the paper's budget (500 random sequences x 10 target
# rollouts x H = 105 = 525,000 target samples, 3 source rollouts per sequence), with session 13's
# PolarHalfCheetah recipe (5-member residual ensemble, the branch's inputs and outputs chosen from the data
# with the one-standard-error rule, 400 epochs, batches of 25 sequences) and --fast-loss, without which a
# seed takes ~5 h here. Maps are written gzip-compressed (.map.json.gz, 1.3 MB against 6.6 MB as JSON, since
# the branch's masked weights are zeros; session 19). Each map is deployed with the shipped Ant policy on deploy seeds 0, 1, 2 (10 episodes each).
# usage: [LUMOS_BIN=...] [THREADS=2] [HEAD_THREADS=THREADS] [PARALLEL=1] [EPOCHS=400] [RESUME=1] run.sh TAG "SEEDS" [more flags]
#   HEAD_THREADS: libtorch threads for the head network after sampling (--head-threads; session 19). Seeds 1 and 2 ran
#   THREADS=1 HEAD_THREADS=2 PARALLEL=2 (seed 0 had its head at 2 threads to epoch 372, everything after at 1 x 2);
#   seed 2 (session 20) was stopped in its output search and resumed with RESUME=1 on the closed-form-slope binary.
#   RESUME=1 continues each seed that has a checkpoint in runs/polar_ant_s17/ (nothing is sampled again, and
#   the networks in its .nets/ folder are restored); a seed without one starts afresh.
set -u
cd "$(dirname "$0")/../../../.."
TAG=$1; SEEDS=$2; shift 2
D=docs/results/mlp/polar_ant_s17; W=runs/polar_ant_s17; mkdir -p $W
export PATH=$PWD/.venv/bin:$PATH; BIN=${LUMOS_BIN:-target/release/lumos}; EP=${EPOCHS:-400}
for s in $SEEDS; do
  f=$D/polar-ant_${TAG}_s$s
  [ -s $f.report.json ] || $BIN calibrate --task polar-ant --method mlp --seed $s --epochs $EP --final-epochs $EP \
      --ensemble 5 --batch-sequences 25 --device cpu --train-threads ${THREADS:-2} --head-threads ${HEAD_THREADS:-${THREADS:-2}} --train-parallel ${PARALLEL:-1} --fast-loss \
      --branch-inputs auto --branch-outputs auto --branch-margin 1 --checkpoint $W/${TAG}_s$s.ck \
      $([ "${RESUME:-0}" = 1 ] && [ -f $W/${TAG}_s$s.ck ] && echo --resume $W/${TAG}_s$s.ck) "$@" \
      --json --out $f.map.json.gz > $f.report.json 2> $W/${TAG}_s$s.err \
    || { echo "calibrate $TAG seed $s failed: $(tail -1 $W/${TAG}_s$s.err)"; rm -f $f.report.json; continue; }
  bash docs/results/mlp/deploy_seeds.sh polar-ant $f $W/${TAG}_s${s}_deploy.err
done
