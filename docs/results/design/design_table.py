"""Markdown rows of the `--weights noise` design comparison of one task, from the JSON
that run_design_compare.sh wrote (docs/DESIGN_ACTIONS.md, session 11).

    python3 docs/results/design/design_table.py rotated-halfcheetah
    python3 docs/results/design/design_table.py rotated-ant noise-ridgetwin   (session 14: the Ants' fit)

The second argument is the fit's name suffix (default `noise`, i.e. `--weights noise`).
With a third argument `--deploys`, each map's ratio is the mean over every deploy seed it
was deployed on (`.deploy.json` is seed 0, `.deploy_ds<D>.json` from redeploy.sh seed D),
and only maps with more than one deploy seed are listed (session 15).
"""
import glob
import json
import re
import statistics as st
import sys
from pathlib import Path

task = sys.argv[1] if len(sys.argv) > 1 else "rotated-halfcheetah"
suffix = sys.argv[2] if len(sys.argv) > 2 else "noise"
every_deploy = len(sys.argv) > 3 and sys.argv[3] == "--deploys"
here = Path(__file__).resolve().parent / task
rows: dict = {}
for f in sorted(glob.glob(str(here / f"*-{suffix}-r*-s*.calibrate.json"))):
    m = re.match(rf".*/(.+)-{re.escape(suffix)}-r(\d+)-s(\d+)\.calibrate\.json", f)
    if m is None:  # another fit's file, e.g. `-noise-ridgetwin-` under the suffix `noise`
        continue
    name, seed = m.group(1), int(m.group(3))
    dep = Path(f.replace(".calibrate.json", ".deploy.json"))
    if not dep.exists() or dep.stat().st_size == 0:
        continue
    c = json.loads(Path(f).read_text())
    deps = [dep] + (sorted(Path(f).parent.glob(Path(f).name.replace(".calibrate.json", ".deploy_ds*.json"))) if every_deploy else [])
    deps = [p for p in deps if p.stat().st_size > 0]  # one being written is left out
    if every_deploy and len(deps) < 2:
        continue
    ratios = []
    for p in deps:
        ret = {r["row"]: r["return_mean"] for r in json.loads(p.read_text())["rows"]}
        ratios.append(ret["lifted"] / ret["source"])
    rows.setdefault((c["target_samples"], name), []).append((seed, c["undo_error_max"], st.mean(ratios)))
for (samples, name), v in sorted(rows.items()):
    v.sort()
    errs = " / ".join(f"{e:.3f}" for _, e, _ in v)
    ratios = " / ".join(f"{q:.3f}" for _, _, q in v)
    print(f"| {samples:,} | {name} | {errs} | {st.median(e for _, e, _ in v):.3f} | {ratios} | **{st.mean(q for _, _, q in v):.4f}** |")
