#!/usr/bin/env python
"""How much observation error the source policy tolerates (verification only).

Runs pi_S on a target task whose ground truth is known, fed the TRUE source observation of
each state plus iid Gaussian noise, and reports the returns. The noise's per-component std is
`--scale` times a map's own RMS error on the running gait: the states of pi_S driven by the
true undo (`--gait-episodes` episodes), where the map's lifted observation is compared with
the truth. So it asks: if a map's error were plain noise of its size, what would the
transferred policy score? Components can be restricted (`--components 11,12`). Nothing here
feeds back into calibration.

    .venv/bin/python sim_bridge/scripts/policy_noise.py --task polar-halfcheetah \
        --undo MAP.json --scale 0.5 --episodes 20 --out report.json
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
    """map file whose error sets the noise's size"""
    scale: float = 1.0
    components: str = "all"
    """`all` or a comma list of source components that get noise"""
    episodes: int = 20
    gait_episodes: int = 4
    seed: int = 0
    max_steps: int = 1000
    out: str | None = None


def parse_args(argv=None) -> Args:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        p.add_argument("--" + f.name.replace("_", "-"), type=type(f.default) if f.default is not None else str,
                       default=f.default)
    args = Args(**vars(p.parse_args(argv)))
    if not args.undo:
        p.error("--undo MAP is required")
    if args.scale < 0:
        p.error(f"--scale must be >= 0, got {args.scale}")
    return args


def run_episode(env, policy, info, true_undo, seed: int, max_steps: int, noise=None, rng=None, record=None) -> float:
    o, _ = env.reset(seed=seed)
    total = 0.0
    for _ in range(max_steps):
        s = true_undo(info, o)
        if record is not None:
            record.append((o, s))
        if noise is not None:
            s = s + rng.normal(0.0, noise)
        o, r, term, trunc, _ = env.step(policy.act(s[None])[0])
        total += float(r)
        if term or trunc:
            break
    return total


def main(argv=None) -> dict:
    args = parse_args(argv)
    from lumos_bridge import map_file
    from lumos_bridge.gym_env import TaskEnv
    from lumos_bridge.policy import SourcePolicy
    from lumos_bridge.tasks import task_info, true_undo

    m = map_file.load(args.undo)
    if m.get("task") not in (None, args.task):
        raise SystemExit(f"{args.undo}: a map for task {m.get('task')}, not {args.task}")
    env = TaskEnv(args.task)
    info = task_info(args.task)
    policy = SourcePolicy(m["source"], env.action_space.low, env.action_space.high)
    t0 = time.time()
    # The running gait: pi_S on the truth; the map's error measured there.
    gait: list = []
    for ep in range(args.gait_episodes):
        run_episode(env, policy, info, true_undo, 10_000 + ep, args.max_steps, record=gait)
    x = np.array([g[0] for g in gait])
    s = np.array([g[1] for g in gait])
    err = np.sqrt(((map_file.lift(m, x) - s) ** 2).mean(axis=0))
    sigma = args.scale * err
    if args.components != "all":
        keep = [int(c) for c in args.components.split(",")]
        if any(not 0 <= c < len(sigma) for c in keep):
            raise SystemExit(f"--components {args.components}: each must be in 0..{len(sigma)}")
        sigma[[j for j in range(len(sigma)) if j not in keep]] = 0.0
    rng = np.random.default_rng(args.seed)
    clean = [run_episode(env, policy, info, true_undo, 20_000 + ep, args.max_steps) for ep in range(min(args.episodes, 5))]
    returns = [run_episode(env, policy, info, true_undo, 20_000 + ep, args.max_steps, sigma, rng) for ep in range(args.episodes)]
    steps = (args.gait_episodes + len(clean) + args.episodes) * args.max_steps
    wall = time.time() - t0
    ref = float(np.mean(clean))
    report = {
        "task": args.task, "undo": args.undo, "scale": args.scale, "components": args.components,
        "map_rms_error_on_gait": err.round(5).tolist(), "noise_std": sigma.round(5).tolist(),
        "gait_states": int(len(x)), "clean_returns": clean, "clean_mean": ref,
        "returns": returns, "mean": float(np.mean(returns)), "ratio_to_clean": float(np.mean(returns)) / ref,
        "below_half": int(sum(r < 0.5 * ref for r in returns)), "episodes": args.episodes,
        "steps_per_s": steps / wall, "seconds": wall,
    }
    print(f"scale {args.scale} components {args.components}: mean {report['mean']:.0f} / clean {ref:.0f} = "
          f"{report['ratio_to_clean']:.3f}, {report['below_half']} of {args.episodes} below half; "
          f"{report['steps_per_s']:.0f} steps/s")
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    return report


if __name__ == "__main__":
    main()
