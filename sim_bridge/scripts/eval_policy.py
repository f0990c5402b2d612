#!/usr/bin/env python
"""Evaluate a trained source policy in models/<task> and check its TorchScript export.

    .venv/bin/python sim_bridge/scripts/eval_policy.py --task halfcheetah --episodes 20

1. Rolls out N deterministic episodes with policy.pt + obs_norm.json (the deployment path:
   normalise with the frozen statistics, run policy.pt, clip to the action bounds) on the
   un-normalised Gymnasium env, and reports return mean ± std.
2. Loads the SB3 archive (ppo.zip) separately and compares its predict(deterministic=True)
   with clip(policy.pt(obs')) on the normalised observations visited in those episodes plus
   random ones. SB3's predict clips to the action space, so policy.pt's output is clipped the
   same way before comparing; the unclipped mean action (policy.get_distribution().mode())
   is compared with the raw policy.pt output as well.
Exit status 1 if the max abs difference exceeds --tol.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_ppo import REPO_ROOT, TASKS, evaluate, normalise_obs  # noqa: E402


def load_obs_norm(model_dir: Path) -> dict:
    d = json.loads((model_dir / "obs_norm.json").read_text())
    d["mean"] = np.asarray(d["mean"], dtype=np.float64)
    d["var"] = np.asarray(d["var"], dtype=np.float64)
    return d


def compare(model_dir: Path, obs_norm_batch: np.ndarray) -> dict:
    """Max abs differences between policy.pt and SB3 on normalised observations [N, d]."""
    from stable_baselines3 import PPO

    sb3 = PPO.load(str(model_dir / "ppo.zip"), device="cpu")
    ts = torch.jit.load(str(model_dir / "policy.pt"))
    low, high = sb3.action_space.low, sb3.action_space.high
    x = obs_norm_batch.astype(np.float32)
    with torch.no_grad():
        raw_ts = ts(torch.from_numpy(x)).numpy()
        obs_t, _ = sb3.policy.obs_to_tensor(x)
        raw_sb3 = sb3.policy.get_distribution(obs_t).mode().cpu().numpy()
    pred_sb3, _ = sb3.predict(x, deterministic=True)  # clipped to the action space
    return {
        "n": int(x.shape[0]),
        "max_abs_diff_clipped": float(np.abs(np.clip(raw_ts, low, high) - pred_sb3).max()),
        "max_abs_diff_unclipped": float(np.abs(raw_ts - raw_sb3).max()),
        "frac_actions_outside_bounds": float(np.mean((raw_ts < low) | (raw_ts > high))),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", choices=TASKS, required=True)
    p.add_argument("--model-dir", default=None, help="default <repo>/models/<task>")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=20_000, help="reset seed of the first episode")
    p.add_argument("--random-obs", type=int, default=256, help="extra random normalised observations")
    p.add_argument("--tol", type=float, default=1e-5)
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    model_dir = Path(args.model_dir) if args.model_dir else REPO_ROOT / "models" / args.task
    norm = load_obs_norm(model_dir)
    meta = json.loads((model_dir / "metadata.json").read_text())
    low, high = np.asarray(meta["action_low"]), np.asarray(meta["action_high"])
    ts = torch.jit.load(str(model_dir / "policy.pt"))

    visited: list[np.ndarray] = []

    def act(obs_n: np.ndarray) -> np.ndarray:
        visited.append(obs_n)
        with torch.no_grad():
            a = ts(torch.from_numpy(obs_n[None])).numpy()[0]
        return np.clip(a, low, high)

    t0 = time.time()
    returns = evaluate(args.task, act, norm["mean"], norm["var"], args.episodes, seed=args.seed,
                       eps=norm["epsilon"], clip=norm["clip_obs"])
    print(f"{args.task}: policy.pt over {len(returns)} deterministic episodes: "
          f"{np.mean(returns):.1f} ± {np.std(returns):.1f} (min {np.min(returns):.1f}, "
          f"max {np.max(returns):.1f}; {time.time() - t0:.0f} s)")
    print(f"  metadata eval (SB3 predict, seeds 10000..): {meta['eval']['return_mean']:.1f} ± "
          f"{meta['eval']['return_std']:.1f} over {meta['eval']['episodes']}")

    rng = np.random.default_rng(0)
    d = norm["mean"].shape[0]
    rand = np.clip(rng.normal(size=(args.random_obs, d)) * 2.0, -norm["clip_obs"], norm["clip_obs"])
    seen = np.stack(visited)[:: max(len(visited) // 2000, 1)]
    res = compare(model_dir, np.concatenate([seen, rand]).astype(np.float32))
    print(f"  TorchScript vs SB3 on {res['n']} obs: max|diff| clipped {res['max_abs_diff_clipped']:.2e}, "
          f"unclipped {res['max_abs_diff_unclipped']:.2e} (actions outside bounds: "
          f"{100 * res['frac_actions_outside_bounds']:.1f} %)")
    ok = max(res["max_abs_diff_clipped"], res["max_abs_diff_unclipped"]) <= args.tol
    print("  OK" if ok else f"  MISMATCH > {args.tol}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
