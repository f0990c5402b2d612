"""Rows of a sample-efficiency comparison scored on every deploy seed on record.

For each sweep directory (`sample_efficiency.py run --out DIR`) and budget: per calibration
seed, the mean of the record's own ratio (deploy seed 0) and those of
`redeploy_se.sh` (DIR/<task>/deploys/<samples>-s<seed>_ds<D>.json); then the mean over
seeds. Usage: python3 docs/results/design/se_table.py TASK DIR [DIR ...]
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


def ratios(task_dir: Path, samples: int, seed: int) -> list[float]:
    rec = json.loads((task_dir / f"{samples}-s{seed}.json").read_text())
    out = [rec["ratio"]]
    for p in sorted((task_dir / "deploys").glob(f"{samples}-s{seed}_ds*.json")):
        try:
            out.append(json.loads(p.read_text())["ratio_lifted_over_source"])
        except (json.JSONDecodeError, KeyError) as e:
            sys.exit(f"{p}: not a deploy report ({e}); is its redeploy still running?")
    return out


def main() -> None:
    if len(sys.argv) < 3:
        sys.exit("usage: se_table.py TASK DIR [DIR ...]")
    task = sys.argv[1]
    print("| sweep | target samples | per seed (mean over deploy seeds) | deploy seeds | mean |")
    print("|---|---|---|---|---|")
    for d in sys.argv[2:]:
        task_dir = Path(d) / task
        recs = [json.loads(p.read_text()) for p in sorted(task_dir.glob("*-s*.json"))]
        for samples in sorted({r["target_samples"] for r in recs}):
            seeds = sorted(r["seed"] for r in recs if r["target_samples"] == samples)
            per = [ratios(task_dir, samples, s) for s in seeds]
            means = [sum(r) / len(r) for r in per]
            n_dep = sorted({len(r) for r in per})
            cells = " / ".join(f"{m:.3f}" for m in means)
            print(f"| {Path(d).name} | {samples:,} | {cells} | {'/'.join(map(str, n_dep))} | **{sum(means) / len(means):.3f}** |")


if __name__ == "__main__":
    main()
