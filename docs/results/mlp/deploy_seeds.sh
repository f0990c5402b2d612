#!/usr/bin/env bash
# Deploys the map STEM.map.json.gz (or STEM.map.json where there is no .gz) with the task's shipped source policy on deploy seeds 0, 1 and 2 (10 episodes
# each; DEPLOY_SEEDS="3 4 ..." for others) into STEM.deploy_ds<D>.json, and prints one line: the branch's choice and the verification error where
# the report STEM.report.json has them, the three ratios (b)/(a), their mean, the episodes below half the source
# return, and deploy seed 0's row means. Shared by the PolarHalfCheetah and PolarAnt run scripts.
# usage (repo root): [LUMOS_BIN=...] deploy_seeds.sh TASK STEM [STDERR-FILE]
set -u
TASK=$1; f=$2; ERR=${3:-/dev/null}; BIN=${LUMOS_BIN:-target/release/lumos}
MAP=$f.map.json.gz; [ -f $MAP ] || MAP=$f.map.json
SEEDS=${DEPLOY_SEEDS:-0 1 2}
for ds in $SEEDS; do
  $BIN deploy --task $TASK --undo $MAP --episodes 10 --worlds 10 --seed $ds --wait polite --json \
    > $f.deploy_ds$ds.json 2> $ERR
done
python3 - "$f" $SEEDS <<'PY'
import json, sys
f, seeds = sys.argv[1], sys.argv[2:]
r = json.load(open(f + ".report.json"))
d = [json.load(open(f"{f}.deploy_ds{k}.json")) for k in seeds]
ratios = [x["ratio_lifted_over_source"] for x in d]
low = sum(v < 0.5 * x["rows"][0]["return_mean"] for x in d for v in x["rows"][1]["returns"])
line = [f.split("/")[-1]]
if "branch_inputs" in r:
    outputs = r.get("branch_outputs")  # a plain list in the first (out1112) reports
    outputs = outputs.get("outputs") if isinstance(outputs, dict) else outputs
    line += ["branch in", r["branch_inputs"]["inputs"], "out", outputs]
if (r.get("verification") or {}).get("relative_rms") is not None:
    line += ["verif", round(r["verification"]["relative_rms"], 4)]
line += ["ratios", [round(v, 3) for v in ratios], "mean", round(sum(ratios) / len(ratios), 3), "episodes < half", low, "/", 10 * len(ratios),
         {row["row"]: round(row["return_mean"]) for row in d[0]["rows"]}]
print(*line)
PY
