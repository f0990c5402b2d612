#!/usr/bin/env python
"""How precise an undo map must be for the masked InvertedPendulum policy (verification only).

PixelCartPole's source policy sees only the pole's angle and angular velocity; the cart's
position and velocity are masked. This script runs that shipped policy on InvertedPendulum-v5
fed the TRUE (angle, angular velocity) plus an error of a given absolute size, and records
why each episode ended:
  - `rail`: the cart reached the end of its rail (|x| >= 0.99 of the slider's range 1),
    after which the pole falls;
  - `angle`: the pole fell with the cart inside the rail;
  - `time`: the episode ran its `--max-steps`.
Error kinds: `noise` (iid Gaussian each step, std sigma on the angle and `--vel-ratio` x sigma
on the angular velocity) and `bias` (a constant offset of the same sizes, sign drawn per
episode), the two ways a map's lifted observation can miss. Nothing here calibrates; it
reads the full state only to say why an episode ended.

    .venv/bin/python sim_bridge/scripts/pendulum_noise_tolerance.py --sigmas 0,0.0005,0.001,0.005 \
        --episodes 20 --out docs/results/pixel_tolerance.json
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
    sigmas: str = "0,0.0002,0.0005,0.001,0.002,0.005,0.01"
    """comma list of angle error sizes, radians"""
    vel_ratio: float = 10.0
    """angular-velocity error = vel_ratio x the angle error (rad/s)"""
    kinds: str = "noise,bias"
    episodes: int = 20
    seed: int = 0
    max_steps: int = 1000
    out: str | None = None


def parse_args(argv=None) -> Args:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        p.add_argument("--" + f.name.replace("_", "-"), type=type(f.default) if f.default is not None else str,
                       default=f.default)
    a = Args(**vars(p.parse_args(argv)))
    try:
        sig = [float(s) for s in a.sigmas.split(",") if s.strip()]
    except ValueError:
        p.error(f"--sigmas must be a comma list of numbers, got {a.sigmas!r}")
    if not sig or any(s < 0 or not np.isfinite(s) for s in sig):
        p.error(f"--sigmas must be finite numbers >= 0, got {a.sigmas!r}")
    bad = [k for k in a.kinds.split(",") if k not in ("noise", "bias")]
    if bad or not a.kinds:
        p.error(f"--kinds must list noise and/or bias, got {a.kinds!r}")
    if a.episodes < 1 or a.max_steps < 1:
        p.error("--episodes and --max-steps must be at least 1")
    return a


def episode(env, policy, kind: str, err: np.ndarray, seed: int, max_steps: int, rng) -> tuple[float, str, float]:
    """Return, end reason and the largest |cart x| of one episode."""
    o, _ = env.reset(seed=seed)
    offset = err * rng.choice([-1.0, 1.0], size=2)
    ret, xmax = 0.0, 0.0
    for _ in range(max_steps):
        e = offset if kind == "bias" else rng.normal(0.0, 1.0, 2) * err
        o, r, term, trunc, _ = env.step(policy.act((o[[1, 3]] + e)[None])[0])
        ret += r
        xmax = max(xmax, abs(float(o[0])))
        if term:
            return ret, ("rail" if xmax >= 0.99 else "angle"), xmax
        if trunc:
            break
    return ret, "time", xmax


def main(argv=None) -> dict:
    a = parse_args(argv)
    import gymnasium as gym

    from lumos_bridge.policy import SourcePolicy

    env = gym.make("InvertedPendulum-v5", max_episode_steps=a.max_steps)
    policy = SourcePolicy("invertedpendulum-masked", env.action_space.low, env.action_space.high)
    rows, steps, t0 = [], 0, time.perf_counter()
    for kind in a.kinds.split(","):
        for sigma in [float(s) for s in a.sigmas.split(",") if s.strip()]:
            rng = np.random.default_rng(a.seed)
            err = np.array([sigma, a.vel_ratio * sigma])
            eps = [episode(env, policy, kind, err, a.seed * 100_000 + i, a.max_steps, rng) for i in range(a.episodes)]
            ret = np.array([e[0] for e in eps])
            steps += int(ret.sum())
            ends = {k: sum(e[1] == k for e in eps) for k in ("time", "rail", "angle")}
            rows.append({"kind": kind, "angle_error": sigma, "angvel_error": float(err[1]),
                         "return_mean": float(ret.mean()), "return_min": float(ret.min()),
                         "ratio": float(ret.mean() / a.max_steps), "ends": ends,
                         "cart_x_max_median": float(np.median([e[2] for e in eps]))})
            print(f"{kind:5s} angle error {sigma:<8g} return {ret.mean():7.1f} (min {ret.min():6.1f}) "
                  f"ends {ends}", flush=True)
    dt = time.perf_counter() - t0
    print(f"{steps} steps in {dt:.1f} s ({steps / dt:.0f} steps/s)", file=sys.stderr)
    env.close()
    res = {"args": dataclasses.asdict(a), "env": "InvertedPendulum-v5", "policy": "models/invertedpendulum-masked",
           "rows": rows, "steps_per_s": steps / dt}
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=2) + "\n")
    return res


if __name__ == "__main__":
    main()
