#!/usr/bin/env bash
# usage: [TASK=fusion-ant] [PREFIX=...] run_task.sh NAME ACTIONS HORIZON SEQUENCES ROLLOUTS [SEED [calibrate flags]]
# Files are named PREFIX NAME_sSEED, PREFIX defaulting to "TASK_" (run.sh: none).
# Session 6: RotatedAnt / FusionAnt with the new Ant policy (models/ant, tianshou-256 800k): maps from
# random and source-anchored sequences at about the paper's target budget (530k samples),
# each deployed on 50 episodes (10 worlds, seed 0).
set -u
cd "$(dirname "$0")/../../.."
export PATH=$PWD/.venv/bin:$PATH
D=docs/results/rotated_ant_s6; M=runs/rotated_ant_s6; T=${TASK:-rotated-ant}; mkdir -p $M
NAME=$1; A=$2; H=$3; Q=$4; R=$5; S=${6:-0}; shift $(( $# < 6 ? $# : 6 )); EXTRA="$*"
tag=${PREFIX-${T}_}${NAME}_s$S
target/release/lumos calibrate --task $T --actions $A --horizon $H --sequences $Q --rollouts $R \
  --source-rollouts 2000 --seed $S --sims 2 --json --checkpoint $M/$tag.ck --out $M/$tag.json $EXTRA > $D/$tag.calibrate.json 2> $M/$tag.err || { tail -2 $M/$tag.err; exit 1; }
target/release/lumos deploy --task $T --undo $M/$tag.json --episodes 50 --worlds 10 --seed 0 --wait polite --json > $D/$tag.deploy.json 2>/dev/null
python3 sim_bridge/scripts/closed_loop_map_error.py --task $T --undo $M/$tag.json --episodes 3 --out $D/$tag.closed_loop_error.json > /dev/null 2>&1
python3 -c "
import json
r=json.load(open('$D/$tag.calibrate.json')); d=json.load(open('$D/$tag.deploy.json')); e=json.load(open('$D/$tag.closed_loop_error.json'))
rows={x['row']:x for x in d['rows']}
print('$tag', r['target_samples'], 'err %.3g' % r['undo_error_max'], 'lmin %.2e' % r['lambda_min'], 'rank', r['rank'], '/', r['unknowns'],
      'ratio %.3f' % d['ratio_lifted_over_source'], 'raw %.3f' % (d['ratio_raw_over_source'] or float('nan')), 'source %.0f lifted %.0f' % (rows['source']['return_mean'], rows['lifted']['return_mean']),
      'closed-loop rel rms %.3f' % e['rel_rms_all'])" | tee -a $D/summary.txt
