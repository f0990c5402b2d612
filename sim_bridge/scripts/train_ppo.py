#!/usr/bin/env python
"""Train a PPO source policy pi_S for lumos with the rl-baselines3-zoo settings.

One file, cleanrl spirit: read it top to bottom.

    nice -n 19 .venv/bin/python sim_bridge/scripts/train_ppo.py --task halfcheetah --seed 0

Outputs in --out (default models/<task>):
    ppo.zip           SB3 archive (PPO.load)
    vecnormalize.pkl  SB3 VecNormalize statistics (VecNormalize.load)
    obs_norm.json     the same observation statistics as plain JSON
    policy.pt         TorchScript: forward(obs_normalised f32 [B, d]) -> deterministic action
                      f32 [B, a], NOT clipped to the action bounds
    metadata.json     command, seed, hyperparameters, evaluation, versions, conventions
Checkpoints (every 100k steps) go to --checkpoint-dir (default runs/<task>, git-ignored).

Normalisation convention (the caller applies it, policy.pt does not):
    obs' = clip((obs - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)
    action = clip(policy.pt(obs'), action_low, action_high)
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch
import torch.nn as nn
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

REPO_ROOT = Path(__file__).resolve().parents[2]
TASKS = ("swimmer", "halfcheetah", "walker2d", "ant", "invertedpendulum-masked")
NORM_EPSILON = 1e-8  # VecNormalize default
CLIP_OBS = 10.0  # VecNormalize default


# --------------------------------------------------------------------------------------
# Arguments
# --------------------------------------------------------------------------------------
@dataclass
class Args:
    task: str = "halfcheetah"
    """one of TASKS"""
    seed: int = 0
    total_timesteps: int = 1_000_000
    out: str | None = None
    """output directory; default <repo>/models/<task>"""
    checkpoint_dir: str | None = None
    """checkpoint directory; default <repo>/runs/<task>"""
    checkpoint_every: int = 100_000
    """env steps between checkpoints (0: none)"""
    eval_episodes: int = 20
    log_every: int = 10_000
    """env steps between progress lines on stdout"""
    resume: str | None = None
    """continue from a checkpoint zip (its *_vecnormalize_*.pkl is found next to it)"""
    note: str | None = None
    """free text stored in metadata.json (e.g. why this checkpoint was exported)"""
    smoke: bool = False
    """tiny end-to-end run: 1024 steps, 1 eval episode, no checkpoints"""
    variant: str = "zoo"
    """hyperparameter set: "zoo" (the task's rl-baselines3-zoo settings) or one of VARIANTS[task]"""
    n_envs: int = 0
    """parallel envs (0: the variant's); n_steps is rescaled so each update sees as many samples"""
    vec: str = "dummy"
    """"dummy" (envs stepped in this process) or "subproc" (one process per env)"""
    device: str = "cpu"
    """torch device for the PPO update ("cpu", "cuda", "auto")"""


def parse_args(argv: list[str] | None = None) -> Args:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            p.add_argument(flag, action="store_true", default=f.default)
        elif f.name == "task":
            p.add_argument(flag, choices=TASKS, default=f.default)
        elif f.name == "vec":
            p.add_argument(flag, choices=("dummy", "subproc"), default=f.default)
        elif f.type in ("int", int):
            p.add_argument(flag, type=lambda s: int(float(s)), default=f.default)
        else:
            p.add_argument(flag, type=str, default=f.default)
    args = Args(**vars(p.parse_args(argv)))
    if args.variant != "zoo" and args.variant not in VARIANTS.get(args.task, {}):
        known = ", ".join(["zoo", *VARIANTS.get(args.task, {})])
        p.error(f"--variant {args.variant!r} is not defined for task {args.task} (known: {known})")
    if args.n_envs < 0:
        p.error(f"--n-envs must be >= 0, got {args.n_envs}")
    try:
        task_config(args.task, args.variant, args.n_envs)
    except ValueError as e:
        p.error(str(e))
    if args.smoke:
        args.total_timesteps = min(args.total_timesteps, 1024)
        args.eval_episodes = min(args.eval_episodes, 1)
        args.checkpoint_every = 0
    if args.out is None:
        args.out = str(REPO_ROOT / "models" / args.task)
    if args.checkpoint_dir is None:
        args.checkpoint_dir = str(REPO_ROOT / "runs" / args.task)
    return args


# --------------------------------------------------------------------------------------
# Tasks: env ids and rl-baselines3-zoo hyperparameters (hyperparams/ppo.yml, -v4 keys)
# --------------------------------------------------------------------------------------
ZOO_POLICY_KWARGS = dict(
    log_std_init=-2.0,
    ortho_init=False,
    activation_fn="ReLU",
    net_arch=dict(pi=[256, 256], vf=[256, 256]),
)

TASK_CONFIGS: dict[str, dict[str, Any]] = {
    "halfcheetah": dict(
        env_id="HalfCheetah-v5",
        n_envs=1,
        ppo=dict(
            n_steps=512, batch_size=64, n_epochs=20, gamma=0.98, gae_lambda=0.92,
            learning_rate=2.0633e-05, ent_coef=0.000401762, clip_range=0.1,
            max_grad_norm=0.8, vf_coef=0.58096,
        ),
        policy_kwargs=ZOO_POLICY_KWARGS,
        zoo_key="HalfCheetah-v4",
    ),
    "swimmer": dict(
        env_id="Swimmer-v5",
        n_envs=4,
        # Swimmer inherits the zoo's mujoco-defaults (SB3 defaults otherwise).
        ppo=dict(n_steps=1024, batch_size=256, gamma=0.9999, gae_lambda=0.98, learning_rate=6e-4),
        policy_kwargs=None,
        zoo_key="Swimmer-v4",
    ),
    "walker2d": dict(
        env_id="Walker2d-v5",
        n_envs=1,
        ppo=dict(
            n_steps=512, batch_size=32, n_epochs=20, gamma=0.99, gae_lambda=0.95,
            learning_rate=5.05041e-05, ent_coef=0.000585045, clip_range=0.1,
            max_grad_norm=1.0, vf_coef=0.871923,
        ),
        policy_kwargs=None,
        zoo_key="Walker2d-v4",
    ),
    "ant": dict(
        env_id="Ant-v5",
        n_envs=1,
        ppo=dict(),  # zoo Ant-v4: SB3 defaults + VecNormalize
        policy_kwargs=None,
        zoo_key="Ant-v4",
    ),
    "invertedpendulum-masked": dict(
        env_id="InvertedPendulum-v5",
        n_envs=1,
        ppo=dict(
            n_steps=32, batch_size=64, n_epochs=5, gamma=0.999, gae_lambda=0.9,
            learning_rate=0.000222425, ent_coef=1.37976e-07, clip_range=0.4,
            max_grad_norm=0.3, vf_coef=0.19816,
        ),
        policy_kwargs=None,
        zoo_key="InvertedPendulum-v2 (applied to the masked v5 task)",
        obs_indices=[1, 3],  # keep pole angle, pole angular velocity
    ),
}


# Beyond the zoo: named variants for tasks whose zoo settings miss the quality bar.
# Each entry overrides keys of TASK_CONFIGS[task]; "ppo" entries update the zoo's dict,
# "lr_schedule": "linear" anneals learning_rate to 0 over the run. Ant-v5 with the zoo's
# settings plateaus at 300-470 over two seeds (docs/POLICIES.md): its surviving episodes
# stand still and its moving ones hop over healthy_z 1.0. The variants lower the initial
# action noise, which is what the zoo does for its tuned MuJoCo tasks.
VARIANTS: dict[str, dict[str, dict[str, Any]]] = {
    "ant": {
        # SB3 defaults, but the tuned tasks' policy: log_std -2, no orthogonal init, ReLU 256x256
        "lowstd": dict(n_envs=8, ppo=dict(n_steps=256), policy_kwargs=ZOO_POLICY_KWARGS),
        # the HalfCheetah zoo set as a whole, applied to Ant
        "hc": dict(n_envs=1, ppo=dict(TASK_CONFIGS["halfcheetah"]["ppo"]), policy_kwargs=ZOO_POLICY_KWARGS),
        # Tianshou's MuJoCo PPO benchmark settings (Ant-v3 3258 at 1M): 64x64 tanh, log_std
        # -0.5, value coefficient 0.25, 16 envs x 128 steps, learning rate annealed to 0
        "tianshou": dict(n_envs=16, ppo=dict(n_steps=128, vf_coef=0.25, max_grad_norm=0.5),
                         policy_kwargs=dict(log_std_init=-0.5), lr_schedule="linear"),
        # the same with the tuned tasks' 256x256 ReLU policy and log_std -1
        "tianshou-256": dict(n_envs=16, ppo=dict(n_steps=128, vf_coef=0.25, max_grad_norm=0.5),
                             policy_kwargs=dict(log_std_init=-1.0, ortho_init=False, activation_fn="ReLU",
                                                net_arch=dict(pi=[256, 256], vf=[256, 256])),
                             lr_schedule="linear"),
    },
}


def task_config(task: str, variant: str, n_envs: int = 0) -> dict[str, Any]:
    """The zoo config of the task with a variant's overrides and an n_envs override applied.

    Changing n_envs rescales n_steps (per env) so one update still sees n_steps * n_envs
    samples, the quantity the zoo's settings were tuned for."""
    cfg = dict(TASK_CONFIGS[task])
    cfg["ppo"] = dict(cfg["ppo"])
    cfg["variant"] = variant
    if variant != "zoo":
        over = VARIANTS[task][variant]
        for k, v in over.items():
            if k == "ppo":
                cfg["ppo"].update(v)
            else:
                cfg[k] = v
    if n_envs and n_envs != cfg["n_envs"]:
        per_update = cfg["ppo"].get("n_steps", 2048) * cfg["n_envs"]
        if per_update % n_envs:
            raise ValueError(f"--n-envs {n_envs} does not divide the {per_update} samples per update")
        cfg["ppo"]["n_steps"] = per_update // n_envs
        cfg["n_envs"] = n_envs
    return cfg


class ObsIndexWrapper(gym.ObservationWrapper):
    """Keep only the listed observation components (a partially observed task)."""

    def __init__(self, env: gym.Env, indices: list[int]):
        super().__init__(env)
        self.indices = np.asarray(indices, dtype=np.int64)
        box = env.observation_space
        self.observation_space = gym.spaces.Box(
            low=box.low[self.indices], high=box.high[self.indices], dtype=box.dtype
        )

    def observation(self, observation):
        return observation[self.indices]


def make_env(task: str) -> gym.Env:
    """One un-normalised environment of the task (no Monitor, no VecNormalize)."""
    cfg = TASK_CONFIGS[task]
    env = gym.make(cfg["env_id"])
    if "obs_indices" in cfg:
        env = ObsIndexWrapper(env, cfg["obs_indices"])
    return env


def resolve_policy_kwargs(pk: dict[str, Any] | None) -> dict[str, Any] | None:
    if pk is None:
        return None
    pk = dict(pk)
    if isinstance(pk.get("activation_fn"), str):
        pk["activation_fn"] = getattr(nn, pk["activation_fn"])
    return pk


# --------------------------------------------------------------------------------------
# Progress logging
# --------------------------------------------------------------------------------------
class ProgressCallback(BaseCallback):
    """Print steps, steps/s and the mean return of the last 20 (Monitor, raw-reward) episodes."""

    def __init__(self, log_every: int, total: int):
        super().__init__()
        self.log_every = log_every
        self.total = total
        self.next_log = log_every
        self.t0 = time.time()
        self.start_steps = 0

    def _on_training_start(self) -> None:
        self.t0 = time.time()
        self.start_steps = self.num_timesteps
        # a resumed run starts mid-way: log on the next multiple, not once per step until caught up
        self.next_log = (self.num_timesteps // self.log_every + 1) * self.log_every

    def steps_per_s(self) -> float:
        return (self.num_timesteps - self.start_steps) / max(time.time() - self.t0, 1e-9)

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_log:
            self.next_log += self.log_every
            eps = list(self.model.ep_info_buffer)[-20:]
            ret = f"{np.mean([e['r'] for e in eps]):9.1f}" if eps else "      n/a"
            sps = self.steps_per_s()
            eta = (self.total - self.num_timesteps) / max(sps, 1e-9)
            print(
                f"[{datetime.datetime.now(datetime.UTC):%H:%M:%S}] steps {self.num_timesteps:>8d}"
                f"  steps/s {sps:7.1f}  ep_return(last {len(eps)}) {ret}  eta {eta / 60:6.1f} min",
                flush=True,
            )
        return True


# --------------------------------------------------------------------------------------
# TorchScript export
# --------------------------------------------------------------------------------------
class DeterministicActor(nn.Module):
    """forward(obs_normalised [B, d]) -> mean action [B, a] (no clipping, no normalisation)."""

    def __init__(self, policy):
        super().__init__()
        self.features = policy.pi_features_extractor  # Flatten for MlpPolicy
        self.policy_net = policy.mlp_extractor.policy_net
        self.action_net = policy.action_net

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.action_net(self.policy_net(self.features(obs)))


def ppo_kwargs(cfg: dict[str, Any]) -> dict[str, Any]:
    """PPO keyword arguments of a task_config: "lr_schedule": "linear" anneals learning_rate
    to 0 over the run (SB3's progress_remaining, which a resumed learn() with
    reset_num_timesteps=False keeps counting over the whole run)."""
    kw = dict(cfg["ppo"])
    if cfg.get("lr_schedule") == "linear":
        lr0 = kw.get("learning_rate", 3e-4)
        kw["learning_rate"] = lambda progress_remaining: lr0 * progress_remaining
    return kw


def export_torchscript(model: PPO, obs_dim: int, path: Path) -> None:
    actor = DeterministicActor(model.policy).to("cpu").eval()
    example = torch.zeros(1, obs_dim, dtype=torch.float32)
    with torch.no_grad():
        traced = torch.jit.trace(actor, example)
    traced = torch.jit.freeze(traced.eval())
    traced.save(str(path))


# --------------------------------------------------------------------------------------
# Evaluation on the un-normalised env with frozen statistics
# --------------------------------------------------------------------------------------
def normalise_obs(obs: np.ndarray, mean: np.ndarray, var: np.ndarray,
                  eps: float = NORM_EPSILON, clip: float = CLIP_OBS) -> np.ndarray:
    return np.clip((obs - mean) / np.sqrt(var + eps), -clip, clip).astype(np.float32)


def evaluate(task: str, act_fn, mean: np.ndarray, var: np.ndarray, episodes: int,
             seed: int = 10_000, eps: float = NORM_EPSILON, clip: float = CLIP_OBS) -> list[float]:
    """act_fn(obs_normalised [d]) -> action (already clipped). Returns episode returns."""
    env = make_env(task)
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done, total = False, 0.0
        while not done:
            action = act_fn(normalise_obs(obs, mean, var, eps, clip))
            obs, r, terminated, truncated, _ = env.step(action)
            total += float(r)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return returns


# --------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    torch.set_num_threads(1)
    cfg = task_config(args.task, args.variant, args.n_envs)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_dir = Path(args.checkpoint_dir)
    command = " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]) if argv is None \
        else " ".join(shlex.quote(a) for a in ["train_ppo.py", *argv])
    print(f"task {args.task} ({cfg['env_id']}), seed {args.seed}, {args.total_timesteps} steps -> {out}",
          flush=True)

    vec_cls = SubprocVecEnv if args.vec == "subproc" else DummyVecEnv
    venv = make_vec_env(lambda: make_env(args.task), n_envs=cfg["n_envs"], seed=args.seed, vec_env_cls=vec_cls)
    gamma = cfg["ppo"].get("gamma", 0.99)
    if args.resume:
        ckpt = Path(args.resume)
        steps = ckpt.stem.split("_")[-2]
        vn_path = ckpt.with_name(ckpt.name.replace(f"_{steps}_steps.zip", f"_vecnormalize_{steps}_steps.pkl"))
        venv = VecNormalize.load(str(vn_path), venv)
        venv.training, venv.norm_reward = True, True
        model = PPO.load(str(ckpt), env=venv, device=args.device)
        print(f"resumed from {ckpt} at {model.num_timesteps} steps", flush=True)
    else:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=gamma,
                            clip_obs=CLIP_OBS, epsilon=NORM_EPSILON)
        model = PPO("MlpPolicy", venv, seed=args.seed, device=args.device, verbose=0,
                    policy_kwargs=resolve_policy_kwargs(cfg["policy_kwargs"]), **ppo_kwargs(cfg))

    progress = ProgressCallback(min(args.log_every, max(args.total_timesteps // 4, 1)), args.total_timesteps)
    callbacks: list[BaseCallback] = [progress]
    if args.checkpoint_every > 0:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        callbacks.append(CheckpointCallback(
            save_freq=max(args.checkpoint_every // cfg["n_envs"], 1), save_path=str(ckpt_dir),
            name_prefix="ppo", save_vecnormalize=True))
    t0 = time.time()
    # learn() counts steps from num_timesteps when resuming: ask only for the remainder
    remaining = max(args.total_timesteps - (model.num_timesteps if args.resume else 0), 0)
    model.learn(total_timesteps=remaining, callback=CallbackList(callbacks),
                reset_num_timesteps=not args.resume)
    wall = time.time() - t0
    sps = progress.steps_per_s()
    print(f"training done: {model.num_timesteps} steps in {wall / 60:.1f} min ({sps:.0f} steps/s)", flush=True)

    # ---- artifacts ----
    model.save(str(out / "ppo.zip"))
    venv.save(str(out / "vecnormalize.pkl"))
    mean = venv.obs_rms.mean.astype(np.float64)
    var = venv.obs_rms.var.astype(np.float64)
    obs_norm = {"mean": mean.tolist(), "var": var.tolist(), "epsilon": float(venv.epsilon),
                "clip_obs": float(venv.clip_obs), "count": float(venv.obs_rms.count)}
    (out / "obs_norm.json").write_text(json.dumps(obs_norm, indent=1) + "\n")
    obs_dim = int(mean.shape[0])
    export_torchscript(model, obs_dim, out / "policy.pt")

    # ---- evaluation: 20 deterministic episodes, raw env, frozen statistics ----
    low, high = venv.action_space.low, venv.action_space.high
    def act(o):
        a, _ = model.predict(o, deterministic=True)
        return np.clip(a, low, high)
    t_eval = time.time()
    returns = evaluate(args.task, act, mean, var, args.eval_episodes)
    print(f"eval over {len(returns)} deterministic episodes: {np.mean(returns):.1f} ± {np.std(returns):.1f}"
          f"  ({time.time() - t_eval:.0f} s)", flush=True)

    hp = {
        "n_envs": cfg["n_envs"],
        "n_steps": model.n_steps, "batch_size": model.batch_size, "n_epochs": model.n_epochs,
        "gamma": model.gamma, "gae_lambda": model.gae_lambda,
        "learning_rate": cfg["ppo"].get("learning_rate", 3e-4),
        "lr_schedule": cfg.get("lr_schedule", "constant"),
        "variant": cfg["variant"],
        "ent_coef": model.ent_coef, "clip_range": cfg["ppo"].get("clip_range", 0.2),
        "max_grad_norm": model.max_grad_norm, "vf_coef": model.vf_coef,
        "policy": "MlpPolicy", "policy_kwargs": cfg["policy_kwargs"] or "SB3 defaults (pi/vf [64, 64], Tanh, log_std_init 0, ortho_init True)",
        "vecnormalize": {"norm_obs": True, "norm_reward": True, "gamma": gamma,
                         "clip_obs": CLIP_OBS, "clip_reward": 10.0, "epsilon": NORM_EPSILON},
        "zoo_key": cfg["zoo_key"],
        "vec_env": args.vec, "device": args.device,
    }
    metadata = {
        "task": args.task,
        "env_id": cfg["env_id"],
        "obs_indices": cfg.get("obs_indices"),
        "obs_dim": obs_dim,
        "action_dim": int(low.shape[0]),
        "action_low": low.tolist(),
        "action_high": high.tolist(),
        "algorithm": "PPO (stable-baselines3), rl-baselines3-zoo hyperparameters" if cfg["variant"] == "zoo" else f"PPO (stable-baselines3), variant {cfg['variant']} of train_ppo.VARIANTS",
        "command": command,
        "seed": args.seed,
        "total_timesteps": int(model.num_timesteps),
        "requested_timesteps": args.total_timesteps,
        "resumed_from": args.resume,
        "hyperparameters": hp,
        "eval": {
            "episodes": len(returns),
            "return_mean": float(np.mean(returns)),
            "return_std": float(np.std(returns)),
            "returns": returns,
            "deterministic": True,
            "env": f"{cfg['env_id']} un-normalised, frozen obs statistics from obs_norm.json, reset seeds 10000..",
        },
        "note": args.note,
        "train_wall_s": wall if remaining > 0 else None,
        "steps_per_s": sps if remaining > 0 else None,  # None: export of a checkpoint only
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "versions": {
            "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__,
            "gymnasium": gym.__version__,
            "mujoco": __import__("mujoco").__version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
        },
        "files": {
            "ppo.zip": "SB3 PPO archive (PPO.load)",
            "vecnormalize.pkl": "SB3 VecNormalize statistics (VecNormalize.load)",
            "obs_norm.json": "observation statistics: mean, var, epsilon, clip_obs",
            "policy.pt": "TorchScript deterministic actor: forward(obs_normalised float32 [B, d]) -> action float32 [B, a], not clipped",
        },
        "normalisation_convention": (
            "obs' = clip((obs - mean) / sqrt(var + epsilon), -clip_obs, clip_obs) with obs_norm.json; "
            "action = clip(policy.pt(obs'), action_low, action_high). policy.pt does neither step."
        ),
    }
    (out / "metadata.json").write_text(json.dumps(metadata, indent=1) + "\n")
    print(f"wrote {out}", flush=True)
    venv.close()
    return metadata


if __name__ == "__main__":
    main()
