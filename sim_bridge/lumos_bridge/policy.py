"""Shipped source policies (models/<source>/): policy.pt + obs_norm.json.

Convention (models/README.md): obs' = clip((obs - mean) / sqrt(var + eps), -clip, clip),
action = clip(policy.pt(obs'), low, high). Used by the simulator to produce
source-anchored action sequences (a rollout of pi_S in the source task).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

MODELS = Path(os.environ.get("LUMOS_MODELS_DIR", Path(__file__).resolve().parents[2] / "models"))


class PolicyError(Exception):
    """A missing or unreadable policy; the message is one line naming the file."""


class SourcePolicy:
    def __init__(self, source: str, act_low: np.ndarray, act_high: np.ndarray,
                 models: Path | None = None):
        d = (models or MODELS) / source
        pt, norm = d / "policy.pt", d / "obs_norm.json"
        for p in (pt, norm):
            if not p.is_file():
                raise PolicyError(f"no source policy: {p} is missing (train it with "
                                  f"sim_bridge/scripts/train_ppo.py --task {source})")
        try:
            n = json.loads(norm.read_text())
            self.mean = np.asarray(n["mean"], dtype=np.float64)
            self.var = np.asarray(n["var"], dtype=np.float64)
            self.eps = float(n.get("epsilon", 1e-8))
            self.clip = float(n.get("clip_obs", 10.0))
        except (ValueError, KeyError, TypeError) as e:
            raise PolicyError(f"{norm}: cannot read normalisation statistics ({e})") from None
        import torch  # only simulators that roll out a policy pay for importing torch

        torch.set_num_threads(1)
        try:
            self.module = torch.jit.load(str(pt), map_location="cpu").eval()
        except Exception as e:  # noqa: BLE001 - any load failure is a corrupt file to the user
            raise PolicyError(f"{pt}: cannot load TorchScript policy ({type(e).__name__})") from None
        self.torch = torch
        self.low, self.high = np.asarray(act_low), np.asarray(act_high)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic, clipped actions for a batch of raw observations (n, d)."""
        if obs.shape[-1] != self.mean.shape[0]:
            raise PolicyError(f"policy expects obs_dim {self.mean.shape[0]}, got {obs.shape[-1]}")
        x = np.clip((obs - self.mean) / np.sqrt(self.var + self.eps), -self.clip, self.clip)
        with self.torch.no_grad():
            a = self.module(self.torch.as_tensor(x, dtype=self.torch.float32)).numpy()
        return np.clip(a, self.low, self.high)


def source_anchored_actions(sim, policy: SourcePolicy, seed: tuple[int, ...], horizon: int) -> np.ndarray:
    """Actions of one closed-loop rollout of the policy in the source task, (horizon, act_dim).

    An episode that ends early is auto-reset by the simulator and the recording goes on, so
    the sequence always has `horizon` actions.
    """
    obs = sim.reset([seed])
    actions = np.zeros((horizon, sim.act_dim), dtype=np.float64)
    for t in range(horizon):
        actions[t] = policy.act(obs)[0]
        obs, _, _, _ = sim.step(actions[t:t + 1])
    return actions
