#!/usr/bin/env bash
# Regression direction, same samples: for every (target rollouts, seed) one calibration is
# sampled once (paper's direction, with a checkpoint), refitted from that checkpoint with
# --regress target-on-source (nothing is sampled again), and both maps are deployed on the
# same episodes. One JSON line per map in docs/results/regress/<task>.jsonl.
#
# usage: run_regress.sh TASK HORIZON SEQUENCES SOURCE_ROLLOUTS "ROLLOUTS..." "SEEDS..." [EPISODES]
# e.g.   run_regress.sh rotated-halfcheetah 18 1 5000 "100 250 500 1000 5000" "0 1 2"
set -u
cd "$(dirname "$0")/../../.."
TASK=$1; H=$2; SEQ=$3; SRC=$4; BUDGETS=$5; SEEDS=$6; EPS=${7:-10}
BIN=${LUMOS_BIN:-target/release/lumos}
export PATH=$PWD/.venv/bin:$PATH
W=runs/regress/$TASK; mkdir -p $W
OUT=docs/results/regress/$TASK.jsonl
DEP="--episodes $EPS --worlds $EPS --seed 0 --wait polite --json"
[ -s $W/source.json ] || $BIN deploy --task $TASK --rows source $DEP > $W/source.json 2> $W/source.err || { echo "source deploy failed"; exit 1; }
for R in $BUDGETS; do for S in $SEEDS; do
  tag=r${R}_h${H}_q${SEQ}_s$S
  rm -f $W/$tag.ck
  $BIN calibrate --task $TASK --rollouts $R --horizon $H --sequences $SEQ --source-rollouts $SRC --seed $S \
    --checkpoint $W/$tag.ck --out $W/$tag.fwd.map.json --json > $W/$tag.fwd.cal.json 2> $W/$tag.fwd.err || { echo "calibrate $tag failed"; continue; }
  $BIN calibrate --task $TASK --rollouts $R --horizon $H --sequences $SEQ --source-rollouts $SRC --seed $S \
    --resume $W/$tag.ck --regress target-on-source --out $W/$tag.rev.map.json --json > $W/$tag.rev.cal.json 2> $W/$tag.rev.err || { echo "refit $tag failed"; continue; }
  for dir in fwd rev; do
    $BIN deploy --task $TASK --undo $W/$tag.$dir.map.json --rows lifted $DEP > $W/$tag.$dir.dep.json 2> $W/$tag.$dir.dep.err || echo "deploy $tag $dir failed"
    python3 - "$W" "$tag" "$dir" "$TASK" >> $OUT <<'PY'
import json, sys
w, tag, d, task = sys.argv[1:]
c = json.load(open(f"{w}/{tag}.{d}.cal.json"))
try:
    dep = json.load(open(f"{w}/{tag}.{d}.dep.json")); lifted = dep["rows"][0]["return_mean"]
except Exception:
    lifted = None
src = json.load(open(f"{w}/source.json"))["rows"][0]["return_mean"]
print(json.dumps({"task": task, "regress": c["regress"], "seed": c["seed"], "rollouts": c["target_rollouts"] // c["sequences"],
                  "horizon": c["horizon"], "sequences": c["sequences"], "target_samples": c["target_samples"],
                  "source_samples": c["source_samples"], "undo_error_max": c["undo_error_max"],
                  "lambda_min": c["lambda_min"], "forward_rank": c.get("forward_rank"),
                  "lifted_return": lifted, "source_return": src,
                  "ratio": None if lifted is None else lifted / src}))
PY
    tail -n 1 $OUT | cut -c1-260
  done
  rm -f $W/$tag.ck
done; done
