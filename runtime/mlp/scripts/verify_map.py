"""Lifted-observation error of an undo map file (kind linear or mlp) against a task's
ground truth, on fresh held-out target rollouts under uniform-random actions. Verification
only: the ground truth is read here, never by the runtime's fitting code.

    PYTHONPATH=sim_bridge .venv/bin/python runtime/mlp/scripts/verify_map.py --task polar-halfcheetah \
        --map models/maps/polar-halfcheetah.json [--horizon 17] [--sequences 8] [--rollouts 32] [--seed 999]

Prints one JSON line: rms, relative_rms (RMS error over the RMS spread of U*(x)), max_abs,
and the same restricted to the transformed components (the polar pairs).
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass

import numpy as np

from lumos_bridge.map_file import lift, read
from lumos_bridge.tasks import make_simulator, task_info


@dataclass
class Args:
    task: str
    map: str
    horizon: int = 0  # 0 = d_T
    sequences: int = 8
    rollouts: int = 32
    seed: int = 999


def true_undo(info: dict, x: np.ndarray) -> tuple[np.ndarray, list[int]]:
    gt = info.get("ground_truth") or {}
    if gt.get("kind") == "polar":
        y = x.copy()
        idx = []
        for i, j in gt["pairs"]:
            r, th = x[:, i], x[:, j]
            y[:, i], y[:, j] = r * np.cos(th), r * np.sin(th)
            idx += [i, j]
        return y, idx
    lin = info.get("ground_truth_undo")
    if lin:
        a = np.zeros((lin["rows"], lin["cols"]))
        for i, j, v in lin["entries"]:
            a[i, j] = v
        return x @ a.T + np.array(lin["bias"]), list(range(lin["rows"]))
    raise SystemExit(f"task {info['name']} has no closed-form ground truth")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", required=True)
    p.add_argument("--map", required=True)
    for f in ("horizon", "sequences", "rollouts", "seed"):
        p.add_argument(f"--{f}", type=int, default=Args.__dataclass_fields__[f].default)
    a = Args(**vars(p.parse_args()))
    t0 = time.time()
    info = task_info(a.task)
    m = read(a.map)
    sim = make_simulator(a.task, "target", 1)
    horizon = a.horizon or info["obs_dim"]
    rng = np.random.default_rng(a.seed)
    xs = []
    for j in range(a.sequences):
        acts = rng.uniform(sim.act_low, sim.act_high, size=(horizon - 1, sim.act_dim))
        obs = sim.open_loop(acts, [(a.seed, 1, 50_000 + j, r) for r in range(a.rollouts)], horizon)
        xs.append(obs.reshape(-1, obs.shape[-1]))
    x = np.concatenate(xs)
    y_true, idx = true_undo(info, x)
    y = lift(m, x)
    err = y - y_true
    spread = y_true - y_true.mean(0)
    out = {
        "task": a.task, "map": a.map, "kind": m["kind"], "samples": int(x.shape[0]),
        "rms": float(np.sqrt((err ** 2).mean())),
        "relative_rms": float(np.sqrt((err ** 2).sum() / (spread ** 2).sum())),
        "max_abs": float(np.abs(err).max()),
        "transformed": idx,
        "transformed_relative_rms": float(np.sqrt((err[:, idx] ** 2).sum() / (spread[:, idx] ** 2).sum())),
        "others_relative_rms": float(np.sqrt((np.delete(err, idx, 1) ** 2).sum() / max((np.delete(spread, idx, 1) ** 2).sum(), 1e-30)))
        if len(idx) < x.shape[1] else None,
        "seconds": time.time() - t0,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
