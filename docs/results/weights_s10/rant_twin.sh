#!/bin/bash
# session 10: rotated-ant (530k, calibration seed 0): --weights noise --ridge twin refit of tasks_noise.sh's checkpoint
cd /work/main
export PATH=$PWD/.venv/bin:$PATH
B=runs/s10/lumos_wls2; O=runs/s10/tasks
$B calibrate --task rotated-ant --horizon 106 --rollouts 5000 --source-rollouts 2000 --seed 0 --sims 2 --weights noise --ridge twin --resume $O/rant.ck.json --checkpoint /tmp/scr_ra.ck.json --json --out $O/rant_noise_twin.map.json > $O/rant_noise_twin.calibrate.json 2> $O/rant_noise_twin.calibrate.err
$B deploy --task rotated-ant --undo $O/rant_noise_twin.map.json --episodes 50 --worlds 10 --seed 0 --wait polite --json > $O/rant_noise_twin.deploy.json 2> $O/rant_noise_twin.deploy.err
echo "rant noise_twin $(python3 -c "import json;r=json.load(open('$O/rant_noise_twin.calibrate.json'));print('ridge', r['ridge'], 'err', round(r['undo_error_max'],3))") ratio $(python3 -c "import json;print(round(json.load(open('$O/rant_noise_twin.deploy.json'))['ratio_lifted_over_source'],3))")"
