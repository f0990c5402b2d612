"""Table of docs/results/regress/<task>.jsonl: per target budget and direction, the mean
over seeds of the max-entry map error and of the deploy ratio (with the per-seed ratios)."""
import json, sys
from collections import defaultdict
rows = [json.loads(l) for l in open(sys.argv[1])]
g = defaultdict(list)
for r in rows:
    g[(r["target_samples"], r["regress"])].append(r)
print("| target samples | regress | seeds | ‖Û−U*‖_max (mean) | (b)/(a) mean | per seed |")
print("|---|---|---|---|---|---|")
for (n, reg), rs in sorted(g.items()):
    rs.sort(key=lambda r: r["seed"])
    e = sum(r["undo_error_max"] for r in rs) / len(rs)
    q = [r["ratio"] for r in rs]
    print(f"| {n:,} | {reg} | {len(rs)} | {e:.3f} | {sum(q) / len(q):.3f} | {' / '.join(f'{x:.2f}' for x in q)} |")
