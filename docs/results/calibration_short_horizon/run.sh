# Fusion-halfcheetah with a short horizon (H = 24 instead of d_T + 1 = 171), 2 random sequences, 5000 source rollouts;
# deployed with the 700k policy (10 episodes x 10 worlds, deploy seed 0). usage: run.sh ROLLOUTS HORIZON SEQUENCES SEED
set -u; cd "$(dirname "$0")/../../.."; mkdir -p ${OUT:-runs/fhc_short}; export PATH=$PWD/.venv/bin:$PATH
R=$1; H=$2; Q=$3; S=$4; tag=r${R}_h${H}_q${Q}_s$S
nice target/release/lumos calibrate --task fusion-halfcheetah --rollouts $R --horizon $H --sequences $Q --source-rollouts 5000 --seed $S --out ${OUT:-runs/fhc_short}/$tag.map.json --json > ${OUT:-runs/fhc_short}/$tag.cal.json 2> ${OUT:-runs/fhc_short}/$tag.err
nice target/release/lumos deploy --task fusion-halfcheetah --undo ${OUT:-runs/fhc_short}/$tag.map.json --episodes 10 --worlds 10 --seed 0 --wait polite --json > ${OUT:-runs/fhc_short}/$tag.dep.json 2>/dev/null
python3 -c "import json;c=json.load(open('${OUT:-runs/fhc_short}/$tag.cal.json'));d=json.load(open('${OUT:-runs/fhc_short}/$tag.dep.json'));print('$tag', c['target_samples'], round(d['ratio_lifted_over_source'],3), {x['row']:round(x['return_mean']) for x in d['rows']})"
