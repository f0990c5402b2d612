"""Markdown rows of the `--weights noise` design comparison of one task, from the JSON
that run_design_compare.sh wrote (docs/DESIGN_ACTIONS.md, session 11).

    python3 docs/results/design/design_table.py rotated-halfcheetah
    python3 docs/results/design/design_table.py rotated-ant noise-ridgetwin   (session 14: the Ants' fit)

The second argument is the fit's name suffix (default `noise`, i.e. `--weights noise`).
"""
import glob
import json
import re
import statistics as st
import sys
from pathlib import Path

task = sys.argv[1] if len(sys.argv) > 1 else "rotated-halfcheetah"
suffix = sys.argv[2] if len(sys.argv) > 2 else "noise"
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
    c, d = json.loads(Path(f).read_text()), json.loads(dep.read_text())
    ret = {r["row"]: r["return_mean"] for r in d["rows"]}
    rows.setdefault((c["target_samples"], name), []).append((seed, c["undo_error_max"], ret["lifted"] / ret["source"]))
for (samples, name), v in sorted(rows.items()):
    v.sort()
    errs = " / ".join(f"{e:.3f}" for _, e, _ in v)
    ratios = " / ".join(f"{q:.3f}" for _, _, q in v)
    print(f"| {samples:,} | {name} | {errs} | {st.median(e for _, e, _ in v):.3f} | {ratios} | **{st.mean(q for _, _, q in v):.4f}** |")
