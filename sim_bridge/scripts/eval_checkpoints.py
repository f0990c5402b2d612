#!/usr/bin/env python
"""Rank a PPO run's checkpoints by how reliably they solve the source task.

A transferred policy inherits its source policy's failures: a HalfCheetah that flips in
one source episode in five caps every lifted return at 0.8 of what it could be, whatever
the undo map. This script evaluates each checkpoint `ppo_<N>_steps.zip` (with its
`ppo_vecnormalize_<N>_steps.pkl`) of a `train_ppo.py` run on deterministic episodes and
ranks them by their worst episodes, so one can export the most reliable one:

    .venv/bin/python sim_bridge/scripts/eval_checkpoints.py --task halfcheetah \
        --dir runs/halfcheetah --min-steps 800000 --episodes 20 --seed 30000 --out sel.json

Selection seeds (default 30000-) differ from the export's evaluation seeds (10000-, written
by train_ppo.py into metadata.json), so the exported figure is not the one it was chosen on.
Export the chosen one with
`train_ppo.py --task T --resume DIR/ppo_<N>_steps.zip --total-timesteps <N> --checkpoint-every 0`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stable_baselines3 import PPO  # noqa: E402

from train_ppo import TASKS, evaluate  # noqa: E402


@dataclass
class Args:
    task: str = "halfcheetah"
    """one of train_ppo.TASKS"""
    dir: str = "runs/halfcheetah"
    """checkpoint directory of a train_ppo.py run"""
    min_steps: int = 0
    """skip checkpoints before this many steps"""
    max_steps: int = 1 << 62
    """skip checkpoints after this many steps"""
    every: int = 1
    """evaluate every k-th checkpoint of those in range"""
    episodes: int = 20
    seed: int = 30_000
    """reset seed of the first episode (selection seeds; keep them apart from 10000-)"""
    fail_below: float = 0.5
    """an episode fails when its return is below this fraction of the checkpoint's median"""
    out: str | None = None
    """write the ranking as JSON here"""


def parse_args(argv: list[str] | None = None) -> Args:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.name == "task":
            p.add_argument(flag, choices=TASKS, default=f.default)
        elif f.type in ("int", int):
            p.add_argument(flag, type=lambda s: int(float(s)), default=f.default)
        elif f.type in ("float", float):
            p.add_argument(flag, type=float, default=f.default)
        else:
            p.add_argument(flag, type=str, default=f.default)
    return Args(**vars(p.parse_args(argv)))


def checkpoints(d: Path, lo: int, hi: int, every: int) -> list[tuple[int, Path, Path]]:
    found = []
    for z in d.glob("ppo_*_steps.zip"):
        m = re.fullmatch(r"ppo_(\d+)_steps\.zip", z.name)
        if not m:
            continue
        n = int(m.group(1))
        pkl = d / f"ppo_vecnormalize_{n}_steps.pkl"
        if lo <= n <= hi and pkl.exists():
            found.append((n, z, pkl))
    found.sort()
    return found[::max(every, 1)]


def main(argv: list[str] | None = None) -> list[dict]:
    a = parse_args(argv)
    torch.set_num_threads(1)
    d = Path(a.dir)
    if not d.is_dir():
        sys.exit(f"eval_checkpoints: --dir {d} is not a directory")
    cks = checkpoints(d, a.min_steps, a.max_steps, a.every)
    if not cks:
        sys.exit(f"eval_checkpoints: no ppo_<N>_steps.zip with its vecnormalize .pkl in {d} "
                 f"between {a.min_steps} and {a.max_steps} steps")
    rows = []
    for n, z, pkl in cks:
        t0 = time.perf_counter()
        model = PPO.load(str(z), device="cpu")
        with open(pkl, "rb") as fh:
            vn = pickle.load(fh)
        mean, var = vn.obs_rms.mean.astype(np.float64), vn.obs_rms.var.astype(np.float64)
        lo, hi = model.action_space.low, model.action_space.high

        def act(obs_n: np.ndarray) -> np.ndarray:
            action, _ = model.predict(obs_n.astype(np.float32), deterministic=True)
            return np.clip(action, lo, hi)

        rets = np.array(evaluate(a.task, act, mean, var, a.episodes, seed=a.seed,
                                 eps=float(vn.epsilon), clip=float(vn.clip_obs)))
        med = float(np.median(rets))
        fails = int(np.sum(rets < a.fail_below * med)) if med > 0 else int(np.sum(rets <= 0))
        row = {"steps": n, "mean": float(rets.mean()), "std": float(rets.std()), "min": float(rets.min()),
               "median": med, "failures": fails, "returns": rets.round(1).tolist(),
               "seconds": time.perf_counter() - t0}
        rows.append(row)
        print(f"{n:>9d} steps  mean {row['mean']:8.1f} ± {row['std']:7.1f}  min {row['min']:8.1f}  "
              f"failures {fails}/{a.episodes}  ({row['seconds']:.0f} s)", flush=True)
    # most reliable first: fewest failures, then the best worst episode, then the mean
    ranked = sorted(rows, key=lambda r: (r["failures"], -r["min"], -r["mean"]))
    best = ranked[0]
    print(f"most reliable: {best['steps']} steps (failures {best['failures']}/{a.episodes}, "
          f"min {best['min']:.1f}, mean {best['mean']:.1f})")
    if a.out:
        Path(a.out).write_text(json.dumps({"args": dataclasses.asdict(a), "ranked": ranked}, indent=1) + "\n")
    return ranked


if __name__ == "__main__":
    main()
