#!/usr/bin/env python3
"""Dump observations and stable-baselines3's deterministic actions for a shipped policy.

Reference data for the Rust policy runtime's parity test (runtime/policy/tests/parity.rs):
loads ``<model-dir>/ppo.zip`` and ``<model-dir>/vecnormalize.pkl`` with SB3, draws ``--n``
seeded random raw observations (normal around the VecNormalize mean, 3 standard deviations
wide) plus a few extreme ones that exercise the observation clipping and the action
clipping, and writes

    {"model_dir", "obs_dim", "act_dim", "n", "obs": [[...]], "actions": [[...]]}

to ``--out``, where ``actions = model.predict(vecnormalize.normalize_obs(obs),
deterministic=True)[0]``. Observations are float32 (what the Rust runtime takes) and are
written as the exact decimal of each float32.

    python sim_bridge/scripts/dump_policy_parity.py --model-dir models/swimmer --out /tmp/p.json
"""

from __future__ import annotations

import argparse
import json
import pickle
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model-dir", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--n", type=int, default=64, help="random observations (extreme ones come on top)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(1)
    model = PPO.load(args.model_dir / "ppo.zip", device="cpu")
    # VecNormalize.load(path, venv) is pickle.load + set_venv; normalize_obs needs no venv,
    # so no environment (and no MuJoCo) is created here.
    with open(args.model_dir / "vecnormalize.pkl", "rb") as f:
        vecnorm = pickle.load(f)
    assert isinstance(vecnorm, VecNormalize), type(vecnorm)
    vecnorm.training = False

    mean = np.asarray(vecnorm.obs_rms.mean, dtype=np.float64)
    std = np.sqrt(np.asarray(vecnorm.obs_rms.var, dtype=np.float64) + vecnorm.epsilon)
    d = mean.shape[0]
    rng = np.random.default_rng(args.seed)
    obs = (mean + 3.0 * std * rng.standard_normal((args.n, d))).astype(np.float32)

    clip = float(vecnorm.clip_obs)
    extreme = [
        np.zeros(d),
        mean,  # normalises to 0
        mean + 2.0 * clip * std,  # every component clipped at +clip_obs
        mean - 2.0 * clip * std,  # every component clipped at -clip_obs
        np.full(d, 1e6),
        np.full(d, -1e6),
        np.where(np.arange(d) % 2 == 0, 1e4, -1e4),
        mean + (clip - 1e-3) * std,  # just inside the clip
    ]
    obs = np.concatenate([obs, np.asarray(extreme, dtype=np.float64).astype(np.float32)])

    actions, _ = model.predict(vecnorm.normalize_obs(obs), deterministic=True)
    actions = np.asarray(actions, dtype=np.float32)
    assert actions.shape == (obs.shape[0], model.action_space.shape[0]), actions.shape

    out = {
        "model_dir": str(args.model_dir),
        "seed": args.seed,
        "obs_dim": int(d),
        "act_dim": int(actions.shape[1]),
        "n": int(obs.shape[0]),
        "n_random": args.n,
        # float(np.float32) is the exact value of the float32 as a double: it round-trips.
        "obs": [[float(x) for x in row] for row in obs],
        "actions": [[float(x) for x in row] for row in actions],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out))
    print(f"wrote {obs.shape[0]} observations and SB3 actions to {args.out}")


if __name__ == "__main__":
    main()
