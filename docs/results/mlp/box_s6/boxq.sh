cd /work/main
for s in 0 1 2; do for q in -1 0.01 0.03; do
  .venv/bin/python sim_bridge/scripts/closed_loop_map_error.py --task polar-halfcheetah --undo docs/results/mlp/ensemble_s5/polar-halfcheetah_ens5_s$s.map.json --episodes 10 --box-quantile $q --out runs/s6/boxq_s${s}_q$q.json 2>&1 | grep '^{' | python3 -c "
import sys,json
for l in sys.stdin:
    d=json.loads(l); print($s, $q, 'ret', round(d['return_mean']), 'ratio', round(d['return_mean']/6452,3), [round(r) for r in d['returns']], 'err', round(d['rel_rms_all'],3), 'out', round(d['outside_box_fraction'],3), flush=True)
"
done; done
