#!/usr/bin/env python
"""The sample-efficiency experiment: target samples LUMOS needs vs PPO from scratch.

    # 1. LUMOS budget sweep: `lumos calibrate` at each budget and seed, then `lumos deploy`
    python sim_bridge/scripts/sample_efficiency.py run --task rotated-swimmer \
        --out docs/results/sample_efficiency
    # 2. scratch PPO on the same targets (sim_bridge/scripts/scratch_all.sh OUTDIR MINUTES)
    # 3. samples to 95 % of the source return for each method, and their ratio
    python sim_bridge/scripts/sample_efficiency.py summarize \
        --lumos docs/results/sample_efficiency --scratch runs/scratch \
        --out docs/results/sample_efficiency/summary.json

`run` writes one record per (budget, seed), <out>/<task>/<samples>-s<seed>.json, as soon as
it is measured, and skips records that exist: an interrupted sweep continues where it
stopped. A record holds the calibrate report (target samples, map diagnostics) and the
deploy returns of (a) π_S on the source and (b) π_S∘Û on the target over the same 10
initial states (`lumos deploy --seed 0 --worlds 10 --episodes 10`). Maps go to a scratch
directory (--maps, default a temporary one), not to the results.

Budgets: PRESETS below, one recipe per task (the settings docs/CALIBRATION.md and
docs/DEPLOY.md found to work), varying the target rollouts per sequence; samples =
rollouts x horizon x sequences. LUMOS (MLP) tasks (polar, pixel) are expensive and run only
with --mlp.

`summarize` (no simulation): for each task the threshold is 0.95 x the mean source return
(row a, every record of the task). LUMOS needs the smallest budget whose seed-mean lifted
return reaches it; scratch PPO the first evaluation step whose seed-mean return (seeds at the
same evaluation index) reaches it. A method that never reaches it within what it ran is
reported as a lower bound, ">N" with N its largest budget or step (and `reached: false`);
the ratio is then a lower bound too (scratch) or undefined (LUMOS).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "sim_bridge"))
from lumos_bridge.machine import machine_info  # noqa: E402
THRESHOLD = 0.95

# rollouts: target rollouts per sequence at each budget, smallest first.
PRESETS: dict[str, dict[str, Any]] = {
    # Swimmer transfers even with badly conditioned maps (docs/DEPLOY.md), so the sweep goes
    # down to a single target rollout of 20 steps.
    "rotated-swimmer": dict(method="lin", horizon=20, sequences=1, source_rollouts=2000,
                            rollouts=[1, 2, 5, 10, 50, 250]),
    "fusion-swimmer": dict(method="lin", horizon=81, sequences=1, source_rollouts=2000,
                           rollouts=[1, 2, 5, 20, 100]),
    # two random sequences of H 90 gave the best HalfCheetah maps (docs/DEPLOY.md)
    "rotated-halfcheetah": dict(method="lin", horizon=90, sequences=2, source_rollouts=2000,
                                rollouts=[5, 10, 25, 50, 100, 250, 500, 1000, 2500]),
    "fusion-halfcheetah": dict(method="lin", horizon=171, sequences=2, source_rollouts=2000,
                               rollouts=[10, 25, 50, 100, 250, 500, 2500]),
    "rotated-walker2d": dict(method="lin", horizon=90, sequences=2, source_rollouts=2000,
                             rollouts=[10, 25, 50, 100, 250, 500]),
    "rotated-ant": dict(method="lin", horizon=300, sequences=2, source_rollouts=1000,
                        rollouts=[10, 25, 50, 100, 250]),
    # LUMOS (MLP): many short sequences (docs/MLP.md); epochs from --mlp-epochs
    "polar-halfcheetah": dict(method="mlp", horizon=17, sequences=500, source_rollouts=10,
                              rollouts=[1, 2, 5, 10, 20]),
    # The paper's pixel settings (H 5, 20 source rollouts) at 200 sequences; run with
    # --actions source --mlp-args '--mlp-arch plain --no-input-norm' (docs/MLP.md, session 25:
    # the residual skip and per-pixel input scaling amplify pixel noise the moment loss cannot see).
    "pixelcartpole": dict(method="mlp", horizon=5, sequences=200, source_rollouts=20,
                          rollouts=[3, 5, 10, 25, 50]),
}


def die(msg: str) -> None:
    raise SystemExit(f"sample_efficiency: {msg}")


def lumos_bin() -> str:
    b = os.environ.get("LUMOS_BIN", str(REPO / "target" / "release" / "lumos"))
    if not Path(b).is_file():
        die(f"lumos binary {b} not found (cargo build --release, or set LUMOS_BIN)")
    return b


def write_json_atomic(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)


def run_json(cmd: list[str], what: str) -> dict:
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if p.returncode != 0:
        last = (p.stderr.strip().splitlines() or ["(no stderr)"])[-1]
        die(f"{what} failed (exit {p.returncode}): {last}\n  command: {shlex.join(cmd)}")
    try:
        return json.loads(p.stdout)
    except json.JSONDecodeError:
        die(f"{what} printed no JSON\n  command: {shlex.join(cmd)}")
    raise AssertionError


# --------------------------------------------------------------------------------------
# run: the LUMOS sweep
# --------------------------------------------------------------------------------------
def run(ns: argparse.Namespace) -> None:
    if ns.task not in PRESETS:
        die(f"no budget preset for task '{ns.task}' (known: {', '.join(PRESETS)})")
    preset = dict(PRESETS[ns.task])
    if preset["method"] == "mlp" and not ns.mlp:
        die(f"task '{ns.task}' uses LUMOS (MLP), which is expensive: pass --mlp to run it")
    rollouts = ns.rollouts or preset["rollouts"]
    if any(r < 1 for r in rollouts):
        die(f"--rollouts must be positive, got {rollouts}")
    if (ns.design_criterion or ns.design_budget) and ns.actions != "design":
        die("--design-criterion / --design-budget need --actions design")
    if ns.weights is not None and preset["method"] != "lin":
        die(f"--weights is a LUMOS-LIN setting; task '{ns.task}' uses LUMOS (MLP)")
    if ns.ridge is not None:
        if preset["method"] != "lin":
            die(f"--ridge is a LUMOS-LIN setting; task '{ns.task}' uses LUMOS (MLP)")
        if ns.ridge != "twin":
            try:
                ok = float(ns.ridge) >= 0
            except ValueError:
                ok = False
            if not ok:
                die(f"--ridge must be a number >= 0 or 'twin', got '{ns.ridge}'")
    lumos = lumos_bin()
    out = Path(ns.out) / ns.task
    maps = Path(ns.maps or tempfile.mkdtemp(prefix="lumos-se-maps-"))
    maps.mkdir(parents=True, exist_ok=True)
    h, m = preset["horizon"], preset["sequences"]
    for r in rollouts:
        samples = r * h * m
        for seed in ns.seeds:
            rec_path = out / f"{samples}-s{seed}.json"
            if rec_path.exists():
                print(f"{ns.task} {samples:>8d} samples seed {seed}: exists, skipped", flush=True)
                continue
            map_path = maps / f"{ns.task}-{samples}-s{seed}.json"
            cal = [lumos, "calibrate", "--task", ns.task, "--method", preset["method"],
                   "--rollouts", str(r), "--horizon", str(h), "--sequences", str(m),
                   "--source-rollouts", str(preset["source_rollouts"]), "--seed", str(seed),
                   "--sims", str(ns.sims), "--out", str(map_path), "--json"]
            if ns.actions != "random":
                cal += ["--actions", ns.actions]
            if ns.threads:
                cal += ["--threads", str(ns.threads)]
            if ns.ridge is not None:
                cal += ["--ridge", ns.ridge]
            if ns.weights is not None:
                cal += ["--weights", ns.weights]
            if ns.design_criterion:
                cal += ["--design-criterion", ns.design_criterion]
            if ns.design_budget:
                cal += ["--design-budget", str(ns.design_budget)]
            if preset["method"] == "mlp":
                cal += ["--epochs", str(ns.mlp_epochs), "--device", ns.mlp_device, *shlex.split(ns.mlp_args)]
            t0 = time.time()
            report = run_json(cal, f"calibrate {ns.task} {samples} samples seed {seed}")
            t_cal = time.time() - t0
            dep = [lumos, "deploy", "--task", ns.task, "--undo", str(map_path),
                   "--episodes", str(ns.episodes), "--worlds", str(ns.episodes), "--seed", str(ns.deploy_seed),
                   "--wait", "polite", "--rows", "source,lifted", "--json"]
            t0 = time.time()
            d = run_json(dep, f"deploy {ns.task} {samples} samples seed {seed}")
            t_dep = time.time() - t0
            rows = {row["row"]: row for row in d["rows"]}
            rec = {
                "kind": "lumos_budget", "task": ns.task, "method": preset["method"], "seed": seed,
                "actions": ns.actions, "ridge": report.get("ridge"), "ridge_flag": ns.ridge or "0",
                "weights": report.get("weights", "uniform"),
                **({"design": report["design"]} if report.get("design") else {}),
                "target_samples": report["target_samples"], "rollouts": r, "horizon": h, "sequences": m,
                "source_rollouts": preset["source_rollouts"],
                "calibrate": {k: report.get(k) for k in ("target_samples", "undo_error_max", "undo_error_max_raw",
                                                         "condition_number", "lambda_min", "residual",
                                                         "env_steps_per_s")},
                "source_return": rows["source"]["return_mean"], "source_returns": rows["source"]["returns"],
                "lifted_return": rows["lifted"]["return_mean"], "lifted_returns": rows["lifted"]["returns"],
                "ratio": d.get("ratio_lifted_over_source"),
                "ratio_se": d.get("ratio_lifted_over_source_se"),  # over the paired episodes (lumos deploy)
                "deploy_seed": ns.deploy_seed, "episodes": ns.episodes,
                "commands": {"calibrate": shlex.join(["lumos", *cal[1:]]).replace(str(maps), "$MAPS"),
                             "deploy": shlex.join(["lumos", *dep[1:]]).replace(str(maps), "$MAPS")},
                "wall_s": {"calibrate": round(t_cal, 1), "deploy": round(t_dep, 1)},
                "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                "machine": machine_info(),
            }
            if rec["target_samples"] != samples:
                die(f"calibrate reported {rec['target_samples']} target samples, expected {samples}")
            write_json_atomic(rec_path, rec)
            print(f"{ns.task} {samples:>8d} samples seed {seed}: lifted {rec['lifted_return']:9.1f} / source "
                  f"{rec['source_return']:9.1f} = {rec['ratio']:.3f}"
                  + (f" ± {rec['ratio_se']:.3f}" if rec["ratio_se"] is not None else "") + f"  (err {report.get('undo_error_max')})"
                  f"  [{t_cal:.0f} s + {t_dep:.0f} s]", flush=True)


# --------------------------------------------------------------------------------------
# summarize: samples to 95 %
# --------------------------------------------------------------------------------------
def mean(xs: list[float]) -> float:
    return sum(xs) / len(xs)


def load_lumos(task_dir: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(task_dir.glob("*-s*.json"))]


def lumos_curve(recs: list[dict]) -> list[dict]:
    by: dict[int, list[dict]] = {}
    for r in recs:
        by.setdefault(r["target_samples"], []).append(r)
    out = []
    for s in sorted(by):
        rs = by[s]
        lifted = [r["lifted_return"] for r in rs]
        out.append({"samples": s, "seeds": sorted(r["seed"] for r in rs), "lifted_mean": mean(lifted),
                    "lifted_min": min(lifted), "lifted_max": max(lifted), "lifted_by_seed": lifted,
                    "ratio_mean": mean([r["ratio"] for r in rs])})
    return out


def load_scratch(scratch_dir: Path, task: str) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(scratch_dir.glob(f"{task}-s*/curve.json"))]


def scratch_curve(curves: list[dict]) -> list[dict]:
    """Seed-mean return at each evaluation index k over the seeds that reached it.

    Evaluation k of a run is its first point at or after k * eval_every steps (SB3 steps in
    multiples of n_envs, so seeds land a few steps apart); a later point in the same interval
    (the final one of a run) is not a new index."""
    by: dict[int, list[tuple[int, float]]] = {}
    for c in curves:
        every = c["eval_every"]
        seen: set[int] = set()
        for p in c["points"]:
            k = p["steps"] // every
            if k in seen:
                continue
            seen.add(k)
            by.setdefault(k, []).append((p["steps"], p["return_mean"]))
    out = []
    n = len(curves)
    for k in sorted(by):
        pts = by[k]
        out.append({"steps": max(s for s, _ in pts), "seeds": len(pts), "all_seeds": len(pts) == n,
                    "return_mean": mean([r for _, r in pts]), "return_min": min(r for _, r in pts),
                    "return_max": max(r for _, r in pts)})
    return out


def summarize_task(task: str, recs: list[dict], curves: list[dict]) -> dict:
    source = mean([x for r in recs for x in r["source_returns"]]) if recs else None
    res: dict[str, Any] = {"task": task, "source_return": source,
                           "threshold": THRESHOLD * source if source is not None else None}
    lc = lumos_curve(recs)
    res["lumos"] = {"method": recs[0]["method"] if recs else None, "curve": lc,
                    "seeds": sorted({r["seed"] for r in recs})}
    if source is not None and lc:
        hit = next((p for p in lc if p["lifted_mean"] >= res["threshold"]), None)
        res["lumos"]["reached"] = hit is not None
        res["lumos"]["samples_to_95"] = hit["samples"] if hit else lc[-1]["samples"]
        res["lumos"]["all_seeds_at_that_budget"] = bool(hit and hit["lifted_min"] >= res["threshold"])
    sc = scratch_curve(curves)
    res["scratch"] = {"runs": len(curves), "curve": sc,
                      "seeds": sorted(c["seed"] for c in curves),
                      "steps_by_seed": [c["steps"] for c in curves],
                      "status_by_seed": [c["status"] for c in curves]}
    if source is not None and sc:
        # only indices every seed reached: a mean over fewer seeds is not the same curve
        full = [p for p in sc if p["all_seeds"]]
        hit = next((p for p in full if p["return_mean"] >= res["threshold"]), None)
        res["scratch"]["reached"] = hit is not None
        res["scratch"]["steps_to_95"] = hit["steps"] if hit else (full[-1]["steps"] if full else 0)
        res["scratch"]["best_mean_return"] = max(p["return_mean"] for p in full) if full else None
    L, S = res["lumos"], res["scratch"]
    # a lower bound from a curve that never left step 0 says nothing: no ratio then
    if L.get("reached") and "reached" in S and L["samples_to_95"] > 0 and S["steps_to_95"] > 0:
        res["ratio"] = S["steps_to_95"] / L["samples_to_95"]
        res["ratio_is_lower_bound"] = not S["reached"]
    else:
        res["ratio"], res["ratio_is_lower_bound"] = None, False
    res["text"] = describe(res)
    return res


def describe(res: dict) -> str:
    L, S = res["lumos"], res["scratch"]
    def amount(reached, n):
        return f"{n:,}" if reached else f">{n:,}"
    parts = []
    if "reached" in L:
        parts.append(f"LUMOS {amount(L['reached'], L['samples_to_95'])}")
    if "reached" in S:
        parts.append(f"scratch PPO {amount(S['reached'], S['steps_to_95'])}")
    if res["ratio"] is not None:
        parts.append(f"ratio {'>' if res['ratio_is_lower_bound'] else ''}{res['ratio']:.0f}x")
    return ", ".join(parts)


def summarize(ns: argparse.Namespace) -> None:
    lumos_dir, scratch_dir = Path(ns.lumos), Path(ns.scratch) if ns.scratch else None
    tasks = ns.tasks or sorted(p.name for p in lumos_dir.iterdir() if p.is_dir() and p.name in PRESETS)
    if not tasks:
        die(f"no task directories under {lumos_dir}")
    out: dict[str, Any] = {"threshold": THRESHOLD, "tasks": {},
                           "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                           "command": shlex.join(["sample_efficiency.py", *sys.argv[1:]])}
    for task in tasks:
        recs = load_lumos(lumos_dir / task)
        curves = load_scratch(scratch_dir, task) if scratch_dir else []
        res = summarize_task(task, recs, curves)
        out["tasks"][task] = res
        print(f"{task:22s} source {res['source_return'] if res['source_return'] is not None else float('nan'):9.1f}  "
              f"{res['text']}", flush=True)
    if ns.out:
        write_json_atomic(Path(ns.out), out)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="LUMOS budget sweep of one task")
    r.add_argument("--task", required=True)
    r.add_argument("--out", required=True, help="results directory (records in OUT/<task>/)")
    r.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    r.add_argument("--rollouts", type=int, nargs="+", help="override the preset's rollouts per sequence")
    r.add_argument("--sims", type=int, default=1)
    r.add_argument("--actions", default="random", choices=["random", "extreme", "mixed", "source", "design"],
                   help="lumos calibrate --actions (give each plan its own --out)")
    r.add_argument("--design-criterion", choices=["min-eig", "logdet", "snr", "snr-logdet", "policy"],
                   help="lumos calibrate --design-criterion (with --actions design)")
    r.add_argument("--design-budget", type=int, help="lumos calibrate --design-budget (source rollouts)")
    r.add_argument("--threads", type=int, default=0, help="MuJoCo threads per simulator (0: lumos default)")
    r.add_argument("--ridge", help="lumos calibrate --ridge (R >= 0 or twin) for LUMOS-LIN tasks; default: "
                                   "calibrate's own (0). Give each ridge its own --out")
    r.add_argument("--weights", choices=["uniform", "noise"],
                   help="lumos calibrate --weights for LUMOS-LIN tasks (default: calibrate's own, uniform). "
                        "Give each weighting its own --out")
    r.add_argument("--episodes", type=int, default=10)
    r.add_argument("--deploy-seed", type=int, default=0)
    r.add_argument("--maps", help="directory for the maps (default: a temporary one)")
    r.add_argument("--mlp", action="store_true", help="run LUMOS (MLP) tasks (expensive)")
    r.add_argument("--mlp-epochs", type=int, default=10000)
    r.add_argument("--mlp-device", default="auto")
    r.add_argument("--mlp-args", default="",
                   help="more `lumos calibrate --method mlp` flags, one string (e.g. '--ensemble 5 --branch-inputs auto')")
    s = sub.add_parser("summarize", help="samples to 95 %% of the source return, LUMOS vs scratch PPO")
    s.add_argument("--lumos", required=True, help="the run --out directory")
    s.add_argument("--scratch", help="scratch_all.sh OUTDIR (curves OUTDIR/<task>-s<seed>/curve.json)")
    s.add_argument("--tasks", nargs="+")
    s.add_argument("--out", help="summary JSON")
    ns = p.parse_args(argv)
    (run if ns.cmd == "run" else summarize)(ns)


if __name__ == "__main__":
    main()
