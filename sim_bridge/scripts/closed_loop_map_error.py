#!/usr/bin/env python
"""Where an undo map fails on the states the transferred policy visits (verification only).

Runs pi_S(U^(phi_T)) in a target task whose ground truth is known (the built-in polar and
rotated tasks) and, at every step, compares the lifted observation U^(phi_T(s)) with the
true source observation phi_S(s) of the same state. Reports per component the RMS error,
normalised by the spread of the true component (so 0.1 = a tenth of that component's
range), the fraction of steps whose target observation lies outside the map's training box
(the `extrapolation` box of an MLP map), and the same error inside and outside the box.
Nothing here feeds back into calibration: the truth is read only to measure.

    .venv/bin/python sim_bridge/scripts/closed_loop_map_error.py --task polar-halfcheetah \
        --undo MAP.json --episodes 3 --out report.json

With `--drive truth` the policy acts on the true source observation instead, so every map
is measured on the same states (the source gait); polar tasks also get the transformed
pair's error by radius.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "sim_bridge"))


@dataclass
class Args:
    task: str = "polar-halfcheetah"
    undo: str = ""
    """map file (kind mlp or lin)"""
    episodes: int = 3
    seed: int = 0
    max_steps: int = 1000
    box_quantile: float = -1.0
    """study: replace an MLP map's box by the [q, 1-q] quantiles of fresh calibration-like
    target observations (uniform-random open-loop rollouts of d_T steps); -1 keeps the map's"""
    box_rollouts: int = 2000
    drive: str = "map"
    """`map`: pi_S acts on the lifted observation (the transferred policy's own states);
    `truth`: on the true source observation, so the states are the source gait whatever the
    map (the same states for every map compared)"""
    write_map: str | None = None
    """with --box-quantile: write the re-boxed map there (for `lumos deploy`) and stop"""
    out: str | None = None


def parse_args(argv=None) -> Args:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        p.add_argument("--" + f.name.replace("_", "-"), type=type(f.default) if f.default is not None else str,
                       default=f.default)
    args = Args(**vars(p.parse_args(argv)))
    if not args.undo:
        p.error("--undo MAP is required")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    from lumos_bridge import map_file
    from lumos_bridge.gym_env import TaskEnv
    from lumos_bridge.policy import SourcePolicy
    from lumos_bridge.tasks import task_info, true_undo

    m = map_file.read(args.undo)
    if m.get("task") not in (None, args.task):
        raise SystemExit(f"{args.undo}: a map for task {m.get('task')}, not {args.task}")
    env = TaskEnv(args.task)
    policy = SourcePolicy(m["source"], env.action_space.low, env.action_space.high)
    if args.box_quantile >= 0 and m.get("extrapolation"):
        rng = np.random.default_rng(12345)
        xs = []
        for k in range(args.box_rollouts):
            o, _ = env.reset(seed=10_000_000 + k)
            xs.append(o)
            for _ in range(m["d_t"] - 1):
                o, _, te, tr, _ = env.step(rng.uniform(env.action_space.low, env.action_space.high))
                xs.append(o)
                if te or tr:
                    break
        xs = np.array(xs)
        q = args.box_quantile
        m["extrapolation"]["lo"] = np.quantile(xs, q, axis=0).tolist()
        m["extrapolation"]["hi"] = np.quantile(xs, 1 - q, axis=0).tolist()
        if args.write_map:
            m.setdefault("metadata", {})["rebox"] = {"quantile": q, "rollouts": args.box_rollouts,
                                                     "samples": int(len(xs)), "from": args.undo}
            Path(args.write_map).write_text(json.dumps(m) + "\n")
            print(f"wrote {args.write_map} (box from {len(xs)} target observations, q = {q})")
            return {}
    m = map_file.prepare(m)
    info = task_info(args.task)  # read once: true_undo would load the task file every step
    if args.drive not in ("map", "truth"):
        raise SystemExit(f"--drive must be map or truth, got {args.drive}")
    lifted, true, outside, returns, obs_t = [], [], [], [], []
    t0 = time.time()
    for ep in range(args.episodes):
        obs, _ = env.reset(seed=args.seed + ep)
        total = 0.0
        for _ in range(args.max_steps):
            y = map_file.lift(m, obs)
            lifted.append(y)
            true.append(true_undo(info, obs))
            outside.append(bool(map_file.outside_box(m, obs)))
            act_on = y if args.drive == "map" else true[-1]
            obs_t.append(obs)
            obs, r, term, trunc, _ = env.step(policy.act(act_on[None])[0])
            total += float(r)
            if term or trunc:
                break
        returns.append(total)
    lifted, true, outside = np.array(lifted), np.array(true), np.array(outside)
    spread = true.std(axis=0) + 1e-9
    err = (lifted - true) / spread

    def rms(mask):
        return np.sqrt((err[mask] ** 2).mean(axis=0)).round(4).tolist() if mask.any() else None

    report = {
        "task": args.task, "undo": args.undo, "episodes": args.episodes, "steps": int(len(true)),
        "box_quantile": args.box_quantile,
        "returns": returns, "return_mean": float(np.mean(returns)),
        "rel_rms_per_component": rms(np.ones(len(true), bool)),
        "rel_rms_all": float(np.sqrt((err ** 2).mean())),
        "outside_box_fraction": float(outside.mean()),
        "rel_rms_inside_box": rms(~outside),
        "rel_rms_outside_box": rms(outside),
        "drive": args.drive,
        "seconds": time.time() - t0,
    }
    pairs = info.get("ground_truth", {}).get("pairs") if isinstance(info.get("ground_truth"), dict) else None
    if pairs:
        # Polar tasks: the transformed outputs' RMS error (raw units) by the target's radius.
        x = np.array(obs_t)
        edges = [0, 2, 5, 10, 15, 20, float("inf")]
        report["polar_rms_by_radius"] = []
        for i, j in pairs:
            r = x[:, i]
            for a, b in zip(edges[:-1], edges[1:]):
                k = (r >= a) & (r < b)
                if k.any():
                    e = (lifted - true)[k][:, [i, j]]
                    report["polar_rms_by_radius"].append({"pair": [i, j], "r": [a, b if b < float("inf") else None], "steps": int(k.sum()),
                                                          "rms": float(np.sqrt((e ** 2).mean()))})
    print(json.dumps({k: v for k, v in report.items() if k != "rel_rms_per_component"}))
    print("per component:", report["rel_rms_per_component"])
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    return report


if __name__ == "__main__":
    main()
