cd /work/main
export PATH=$PWD/.venv/bin:$PATH
D=docs/results/mlp/box_s6; mkdir -p $D runs/rebox
for q in 0.01 0.03; do for s in 0 1 2; do
  m=runs/rebox/ens5_s${s}_q$q.map.json
  python3 sim_bridge/scripts/closed_loop_map_error.py --task polar-halfcheetah --undo docs/results/mlp/ensemble_s5/polar-halfcheetah_ens5_s$s.map.json --box-quantile $q --box-rollouts 5000 --write-map $m 2>&1 | grep wrote
  target/release/lumos deploy --task polar-halfcheetah --undo $m --episodes 10 --worlds 10 --wait polite --json > $D/polar-halfcheetah_ens5_s${s}_rebox_q$q.deploy700k.json 2>/dev/null
  python3 -c "import json;d=json.load(open('$D/polar-halfcheetah_ens5_s${s}_rebox_q$q.deploy700k.json'));print('s$s q$q', round(d['ratio_lifted_over_source'],3), {x['row']:round(x['return_mean']) for x in d['rows']}, sorted(round(v) for v in d['rows'][1]['returns'])[:3])" | tee -a $D/summary.txt
done; done
