"""Coverage of the anytime calibration's confidence bound over seeded runs.

Runs `lumos calibrate --tolerance T --json` once per seed on a built-in task (which has a
ground truth, used only to score the runs) and writes one JSON file with every run's
anytime report and a summary: how often the bound at the stop covered the true error,
how often every look's bound did, and the target samples used against the budget.

    .venv/bin/python sim_bridge/scripts/anytime_coverage.py --task rotated-swimmer \
        --rollouts 2000 --source-rollouts 10000 --horizon 40 --tolerance 0.5 --seeds 20 \
        --out docs/results/anytime/rotated-swimmer.json
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True)
    p.add_argument("--rollouts", type=int, required=True, help="target budget per sequence")
    p.add_argument("--source-rollouts", type=int, required=True)
    p.add_argument("--horizon", type=int)
    p.add_argument("--tolerance", type=float, required=True)
    p.add_argument("--confidence", type=float, default=0.95)
    p.add_argument("--groups", type=int)
    p.add_argument("--check-every", type=int)
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--sims", type=int, default=1)
    p.add_argument("--lumos", default=os.environ.get("LUMOS_BIN", str(ROOT / "target/release/lumos")))
    p.add_argument("--extra", default="", help="more calibrate flags, one string, e.g. "
                   "'--weights noise --sequences 2 --actions design --design-criterion snr'")
    p.add_argument("--jobs", type=int, default=1, help="calibrations at a time")
    p.add_argument("--out", required=True)
    a = p.parse_args()

    def one(seed: int, tmp: str) -> dict:
        cmd = [a.lumos, "calibrate", "--task", a.task, "--rollouts", str(a.rollouts),
               "--source-rollouts", str(a.source_rollouts), "--seed", str(seed),
               "--sims", str(a.sims), "--tolerance", str(a.tolerance),
               "--confidence", str(a.confidence), "--out", f"{tmp}/map-{seed}.json", "--json"]
        for flag, v in (("--horizon", a.horizon), ("--groups", a.groups),
                        ("--check-every", a.check_every)):
            if v is not None:
                cmd += [flag, str(v)]
        cmd += shlex.split(a.extra)
        t0 = time.time()
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(f"error: seed {seed}: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}")
        rep = json.loads(r.stdout)
        any_ = rep["anytime"]
        print(f"seed {seed}: used {any_['target_samples_used']}/{any_['target_samples_budget']} "
              f"bound {any_['bound']:.4g} true {any_['true_error']:.4g} covered {any_['covered']}",
              file=sys.stderr)
        return {"seed": seed, "seconds": round(time.time() - t0, 1), **{
            k: any_[k] for k in ("stopped_early", "target_samples_used", "target_samples_budget",
                                 "bound", "true_error", "covered", "looks_made", "looks_planned",
                                 "quantile", "looks")}}

    seeds = range(a.first_seed, a.first_seed + a.seeds)
    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(max(1, a.jobs)) as pool:
        runs = list(pool.map(lambda s: one(s, tmp), seeds))
    looks = [look for run in runs for look in run["looks"]]
    summary = {
        "runs": len(runs),
        "covered_at_stop": sum(r["covered"] for r in runs),
        "coverage_at_stop": sum(r["covered"] for r in runs) / len(runs),
        "looks": len(looks),
        "coverage_every_look": sum(l["true_error"] <= l["bound"] for l in looks) / len(looks),
        "stopped_early": sum(r["stopped_early"] for r in runs),
        "mean_fraction_of_budget": sum(r["target_samples_used"] / r["target_samples_budget"] for r in runs) / len(runs),
        "mean_bound_over_true_error": sum(r["bound"] / r["true_error"] for r in runs) / len(runs),
        "max_true_error_at_stop": max(r["true_error"] for r in runs),
    }
    out = {"command": " ".join(shlex.quote(x) for x in [sys.executable.split("/")[-1]] + sys.argv),
           "summary": summary, "runs": runs}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
