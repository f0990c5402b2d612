#!/bin/bash
# session 10: rotated-ant (530k, calibration seed 0): --weights noise --ridge twin refit of tasks_noise.sh's checkpoint
cd /work/main
export PATH=$PWD/.venv/bin:$PATH
B=runs/s10/lumos_wls2; O=runs/s10/tasks
$B calibrate --task fusion-ant --horizon 212 --sequences 2 --rollouts 1000 --source-rollouts 2000 --seed 0 --sims 2 --weights noise --ridge twin --resume $O/fant.ck.json --checkpoint /tmp/scr_ra.ck.json --json --out $O/fant_noise_twin.map.json > $O/fant_noise_twin.calibrate.json 2> $O/fant_noise_twin.calibrate.err
$B deploy --task fusion-ant --undo $O/fant_noise_twin.map.json --episodes 50 --worlds 10 --seed 0 --wait polite --json > $O/fant_noise_twin.deploy.json 2> $O/fant_noise_twin.deploy.err
echo "fant noise_twin $(python3 -c "import json;r=json.load(open('$O/fant_noise_twin.calibrate.json'));print('ridge', r['ridge'], 'err', round(r['undo_error_max'],3))") ratio $(python3 -c "import json;print(round(json.load(open('$O/fant_noise_twin.deploy.json'))['ratio_lifted_over_source'],3))")"
