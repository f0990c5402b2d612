"""Detection delay and false alarms of `lumos deploy --on-drift warn`.

Deploys pi_S∘U^ (the matched-budget rotated-swimmer map) on
`lumos_bridge.examples.switching_target`: the frame switches from 45 degrees to
`45 + delta` after every world's `--switch-after` episodes, or never (`make_stationary`).
Writes every run's drift report and a summary per setting.

    .venv/bin/python sim_bridge/scripts/drift_table.py --seeds 5 --out docs/results/drift/swimmer.json
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MAP = "models/maps/matched-budget/rotated-swimmer.json"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--deltas", default="90,30,10", help="frame changes in degrees (0: stationary)")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--worlds", type=int, default=2)
    p.add_argument("--steps", type=int, default=300, help="--max-episode-steps")
    p.add_argument("--switch-after", type=int, default=2)
    p.add_argument("--threshold", type=float, default=5.0, help="--drift-threshold")
    p.add_argument("--window", type=int, default=50, help="--drift-window")
    p.add_argument("--consecutive", type=int, default=2, help="--drift-consecutive")
    p.add_argument("--lumos", default=os.environ.get("LUMOS_BIN", str(ROOT / "target/release/lumos")))
    p.add_argument("--out", required=True)
    a = p.parse_args()
    switch_step = a.switch_after * a.steps
    settings = [0.0] + [float(d) for d in a.deltas.split(",") if float(d) != 0.0]
    out = {"command": " ".join(shlex.quote(x) for x in ["python"] + sys.argv), "map": MAP,
           "switch_step": switch_step, "settings": []}
    for delta in settings:
        target = ("lumos_bridge.examples.switching_target:make_stationary" if delta == 0.0
                  else "lumos_bridge.examples.switching_target:make_env")
        runs = []
        for seed in range(a.seeds):
            cmd = [a.lumos, "deploy", "--target-env", target, "--source", "swimmer", "--undo", MAP,
                   "--rows", "source,lifted", "--episodes", str(a.episodes), "--worlds", str(a.worlds),
                   "--max-episode-steps", str(a.steps), "--wait", "polite", "--seed", str(seed),
                   "--on-drift", "warn", "--drift-threshold", str(a.threshold),
                   "--drift-window", str(a.window), "--drift-consecutive", str(a.consecutive), "--json"]
            env = dict(os.environ, LUMOS_SWITCH_AFTER=str(a.switch_after), LUMOS_SWITCH_DEG=str(45.0 + delta))
            r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
            if r.returncode != 0:
                print(r.stderr, file=sys.stderr)
                return 1
            rep = json.loads(r.stdout)
            d = rep["drift"]
            alarm = d["alarm"]
            w = d["config"]["window"]
            thr = d["config"]["threshold"]
            before = [z for i, z in enumerate(d["statistics"]) if delta == 0.0 or (i + 1) * w <= switch_step]
            runs.append({
                "seed": seed, "alarm_step": alarm["step"] if alarm else None,
                "false_alarm": bool(alarm) and (delta == 0.0 or alarm["step"] < switch_step),
                "delay_steps": (alarm["step"] + 1 - switch_step) if (alarm and delta != 0.0 and alarm["step"] >= switch_step) else None,
                "max_statistic_before": max(before) if before else None,
                "windows_above_before": sum(z > thr for z in before), "windows_before": len(before),
                "returns": {row["row"]: row["return_mean"] for row in rep["rows"]},
                "statistics": d["statistics"]})
            print(f"delta {delta}: seed {seed} alarm {runs[-1]['alarm_step']} max before "
                  f"{runs[-1]['max_statistic_before']:.2f}", file=sys.stderr)
        delays = [r["delay_steps"] for r in runs if r["delay_steps"] is not None]
        out["settings"].append({
            "delta_deg": delta, "runs": runs, "config": d["config"],
            "false_alarms": sum(r["false_alarm"] for r in runs),
            "detected": len(delays),
            "delay_steps": delays,
            "windows_above_before": sum(r["windows_above_before"] for r in runs),
            "windows_before": sum(r["windows_before"] for r in runs),
            "max_statistic_before": max(r["max_statistic_before"] for r in runs),
        })
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    print("| change | runs | detected | delay (loop steps) | false alarms | windows above level before the switch | max statistic before |")
    print("|---|---|---|---|---|---|---|")
    for s in out["settings"]:
        n = len(s["runs"])
        name = "none (stationary)" if s["delta_deg"] == 0 else f"45 -> {45 + s['delta_deg']:g} deg"
        delays = ", ".join(str(x) for x in s["delay_steps"]) or "-"
        det = "-" if s["delta_deg"] == 0 else f"{s['detected']}/{n}"
        print(f"| {name} | {n} | {det} | {delays} | {s['false_alarms']}/{n} | "
              f"{s['windows_above_before']}/{s['windows_before']} | {s['max_statistic_before']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
