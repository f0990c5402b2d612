#!/usr/bin/env python
"""PPO from scratch ON A TARGET task: the baseline of the sample-efficiency experiment.

One file, cleanrl spirit: read it top to bottom.

    .venv/bin/python sim_bridge/scripts/scratch_ppo.py --task rotated-swimmer --seed 0 \
        --out runs/scratch/rotated-swimmer-s0 --max-minutes 9 --resume
    .venv/bin/python sim_bridge/scripts/scratch_ppo.py --task rotated-ant --variant tianshou-256 \
        --eval-every 50000 --eval-episodes 10 --out runs/scratch-ant/rotated-ant-s0 --resume

The agent is SB3 PPO with the settings of the target's SOURCE task: its rl-baselines3-zoo
settings (--variant zoo, the default) or one of train_ppo.VARIANTS[source] (--variant NAME,
e.g. tianshou-256 for Ant, the variant that trained models/ant), taken from
train_ppo.task_config(source, variant, n_envs), imported, not copied, and applied as
train_ppo.py applies them (policy_kwargs, n_envs, a linear learning-rate schedule): the same
settings that trained π_S. Trained on the target's own observations
(lumos_bridge.gym_env.TaskEnv: the simulator that `lumos deploy` evaluates on), VecNormalize
on observations and rewards as in train_ppo.py.

Every --eval-every env steps (and at step 0) the deterministic policy is scored on
--eval-episodes episodes whose initial states are those of `lumos deploy --seed
<eval-seed> --worlds <eval-episodes>` (world w from the seed tuple (eval_seed, 7, w)), so
the scratch curve and π_S∘Û are measured on the same starts. Frozen normalisation
statistics, actions clipped to the bounds. Evaluation steps are not counted as samples.

Outputs in --out (written atomically at every evaluation, so a killed run keeps its curve):
    curve.json        learning curve: points [{steps, return_mean, return_std, returns,
                      wall_s, ...}], settings, status (running | capped | done), machine
    checkpoint.zip    SB3 PPO archive of the last evaluation point
    vecnormalize.pkl  its VecNormalize statistics
`--resume` continues from the checkpoint in --out if there is one (else starts fresh),
keeping the curve; `--max-minutes M` saves and exits cleanly after M minutes of this
invocation (SIGTERM/SIGINT do the same), status "capped". Resumed training is not
bit-identical to an uninterrupted run (the rollout buffer in flight and the env RNG are
not saved); the points say which invocation made them.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import shlex
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SIM_BRIDGE = Path(__file__).resolve().parents[1]
for p in (SIM_BRIDGE, SIM_BRIDGE / "scripts"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.vec_env import VecNormalize  # noqa: E402

from lumos_bridge.gym_env import TaskEnv  # noqa: E402
from lumos_bridge.machine import machine_info  # noqa: E402
from lumos_bridge.tasks import TaskError, make_simulator, task_info, task_names  # noqa: E402
from train_ppo import (CLIP_OBS, NORM_EPSILON, TASK_CONFIGS, VARIANTS, ppo_kwargs, resolve_policy_kwargs,  # noqa: E402
                       task_config)

DEPLOY_TAG = 7  # lumos deploy's seed-tuple tag: world w of seed s starts from (s, 7, w)
CURVE, CKPT, VECNORM = "curve.json", "checkpoint.zip", "vecnormalize.pkl"


# --------------------------------------------------------------------------------------
# Arguments
# --------------------------------------------------------------------------------------
@dataclass
class Args:
    task: str = "rotated-swimmer"
    """a target task of `lumos tasks` (a source task works too)"""
    seed: int = 0
    total_timesteps: int = 1_000_000
    out: str | None = None
    """output directory; default runs/scratch/<task>-s<seed>"""
    eval_every: int = 25_000
    """env steps between evaluations (each also writes the checkpoint)"""
    eval_episodes: int = 5
    eval_seed: int = 0
    """initial states of `lumos deploy --seed <eval-seed>`"""
    max_minutes: float = 0.0
    """save and exit cleanly after this many minutes of this invocation (0: no cap)"""
    resume: bool = False
    """continue from <out>/checkpoint.zip if present (else start fresh)"""
    log_every: int = 10_000
    """env steps between progress lines on stdout"""
    smoke: bool = False
    """tiny run for tests: at most 2048 steps, 2 evaluations, 1 episode of <= 50 steps"""
    eval_max_steps: int = 0
    """cut evaluation episodes at this many steps (0: the task's own limit; tests only)"""
    variant: str = "zoo"
    """hyperparameter set of the source task: "zoo" or one of train_ppo.VARIANTS[source]"""
    n_envs: int = 0
    """parallel envs (0: the variant's); n_steps is rescaled as in train_ppo.task_config"""


def parse_args(argv: list[str] | None = None) -> Args:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            p.add_argument(flag, action="store_true", default=f.default)
        elif f.type in ("int", int):
            p.add_argument(flag, type=lambda s: int(float(s)), default=f.default)
        elif f.type in ("float", float):
            p.add_argument(flag, type=float, default=f.default)
        else:
            p.add_argument(flag, type=str, default=f.default)
    args = Args(**vars(p.parse_args(argv)))
    if args.task not in task_names():
        p.error(f"unknown task '{args.task}' (known: {', '.join(task_names())})")
    for name in ("total_timesteps", "eval_every", "eval_episodes", "log_every"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.max_minutes < 0 or not np.isfinite(args.max_minutes):
        p.error(f"--max-minutes must be >= 0, got {args.max_minutes}")
    source = task_info(args.task)["source"]
    if args.variant != "zoo" and args.variant not in VARIANTS.get(source, {}):
        known = ", ".join(["zoo", *VARIANTS.get(source, {})])
        p.error(f"--variant {args.variant!r} is not defined for source task {source} of {args.task} (known: {known})")
    if args.n_envs < 0:
        p.error(f"--n-envs must be >= 0, got {args.n_envs}")
    if source in TASK_CONFIGS:
        try:
            task_config(source, args.variant, args.n_envs)
        except ValueError as e:
            p.error(str(e))
    if args.smoke:
        args.total_timesteps = min(args.total_timesteps, 2048)
        args.eval_every = min(args.eval_every, 1024)
        args.eval_episodes = 1
        args.eval_max_steps = args.eval_max_steps or 50
    if args.out is None:
        args.out = str(SIM_BRIDGE.parent / "runs" / "scratch" / f"{args.task}-s{args.seed}")
    return args


# --------------------------------------------------------------------------------------
# Evaluation: batched deterministic episodes on deploy's initial states
# --------------------------------------------------------------------------------------
def evaluate(task: str, model: PPO, venv: VecNormalize, episodes: int, seed: int,
             max_steps: int = 0) -> tuple[list[float], list[int]]:
    """Returns and lengths of the first episode of each of `episodes` worlds."""
    sim = make_simulator(task, "target", 1)
    try:
        obs = sim.reset([(seed, DEPLOY_TAG, w) for w in range(episodes)])
        mean, var = venv.obs_rms.mean, venv.obs_rms.var
        low, high = sim.act_low, sim.act_high
        ret = np.zeros(episodes)
        length = np.zeros(episodes, np.int64)
        live = np.ones(episodes, bool)
        while live.any():
            o = np.clip((obs - mean) / np.sqrt(var + venv.epsilon), -venv.clip_obs, venv.clip_obs)
            a, _ = model.predict(o.astype(np.float32), deterministic=True)
            obs, r, te, tr = sim.step(np.clip(a, low, high))
            ret[live] += r[live]
            length[live] += 1
            done = te | tr
            if max_steps:
                done |= length >= max_steps
            live &= ~done
        return ret.tolist(), length.tolist()
    finally:
        sim.close()


# --------------------------------------------------------------------------------------
# Curve file, checkpoints
# --------------------------------------------------------------------------------------
def write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)


def save_checkpoint(out: Path, model: PPO, venv: VecNormalize) -> None:
    # model.save appends ".zip" to a name without it: give it the final suffix on a tmp name
    model.save(str(out / "checkpoint.tmp.zip"))
    os.replace(out / "checkpoint.tmp.zip", out / CKPT)
    venv.save(str(out / "vecnormalize.tmp.pkl"))
    os.replace(out / "vecnormalize.tmp.pkl", out / VECNORM)


def machine() -> dict[str, Any]:
    return {**machine_info(), "torch": torch.__version__, "mujoco": __import__("mujoco").__version__}


class EvalCheckpointCallback(BaseCallback):
    """Evaluate + checkpoint every `eval_every` steps; stop at the deadline or on a signal."""

    def __init__(self, args: Args, out: Path, curve: dict, venv: VecNormalize, deadline: float | None):
        super().__init__()
        self.args, self.out, self.curve, self.venv = args, out, curve, venv
        self.deadline = deadline
        self.stop_reason: str | None = None
        self.t0 = time.time()
        self.wall0 = float(curve.get("wall_s", 0.0))  # earlier invocations' wall time
        self.eval_s = 0.0
        self.start_steps = 0
        self.next_eval = 0
        self.next_log = 0

    def wall(self) -> float:
        return self.wall0 + time.time() - self.t0

    def train_steps_per_s(self) -> float:
        busy = time.time() - self.t0 - self.eval_s
        return (self.num_timesteps - self.start_steps) / max(busy, 1e-9)

    def _on_training_start(self) -> None:
        self.t0 = time.time()
        self.start_steps = self.num_timesteps
        k = self.num_timesteps // self.args.eval_every
        # a fresh run is scored at step 0 (the untrained policy); a resumed one at its next multiple
        if self.num_timesteps == 0 and not self.curve["points"]:
            self.evaluate_and_save()
        self.next_eval = (k + 1) * self.args.eval_every
        self.next_log = (self.num_timesteps // self.args.log_every + 1) * self.args.log_every

    def evaluate_and_save(self) -> None:
        t = time.time()
        returns, lengths = evaluate(self.args.task, self.model, self.venv, self.args.eval_episodes,
                                    self.args.eval_seed, self.args.eval_max_steps)
        self.eval_s += time.time() - t
        self.curve["points"].append({
            "steps": int(self.num_timesteps),
            "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
            "returns": returns, "lengths": lengths,
            "wall_s": round(self.wall(), 2),
            "train_steps_per_s": round(self.train_steps_per_s(), 1) if self.num_timesteps > self.start_steps else None,
            "invocation": len(self.curve["invocations"]) - 1,
        })
        self.save("running")
        print(f"[{datetime.datetime.now(datetime.UTC):%H:%M:%S}] eval @ {self.num_timesteps:>8d} steps:"
              f" return {np.mean(returns):9.2f} ± {np.std(returns):7.2f}  ({time.time() - t:.1f} s)", flush=True)

    def save(self, status: str) -> None:
        save_checkpoint(self.out, self.model, self.venv)
        self.curve["status"] = status
        self.curve["steps"] = int(self.num_timesteps)
        self.curve["checkpoint_steps"] = int(self.num_timesteps)
        self.curve["wall_s"] = round(self.wall(), 2)
        inv = self.curve["invocations"][-1]
        inv["end_steps"], inv["train_steps_per_s"] = int(self.num_timesteps), round(self.train_steps_per_s(), 1)
        write_json_atomic(self.out / CURVE, self.curve)

    def _on_step(self) -> bool:
        n = self.num_timesteps
        if n >= self.next_log:
            self.next_log += self.args.log_every
            eps = list(self.model.ep_info_buffer)[-20:]
            r = f"{np.mean([e['r'] for e in eps]):9.2f}" if eps else "      n/a"
            print(f"[{datetime.datetime.now(datetime.UTC):%H:%M:%S}] steps {n:>8d}  steps/s "
                  f"{self.train_steps_per_s():7.1f}  train ep_return(last {len(eps)}) {r}", flush=True)
        if n >= self.next_eval:
            self.next_eval += self.args.eval_every
            self.evaluate_and_save()
        if STOP["signal"] is not None:
            self.stop_reason = f"signal {STOP['signal']}"
        elif self.deadline is not None and time.time() >= self.deadline:
            self.stop_reason = f"--max-minutes {self.args.max_minutes}"
        return self.stop_reason is None


STOP: dict[str, int | None] = {"signal": None}


def _on_signal(signum, _frame) -> None:
    STOP["signal"] = signum  # the callback saves and stops at the next env step


# --------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    t_start = time.time()
    deadline = t_start + 60 * args.max_minutes if args.max_minutes > 0 else None
    torch.set_num_threads(1)
    STOP["signal"] = None
    if argv is None:  # only a real process owns its signals (not a test calling main())
        signal.signal(signal.SIGTERM, _on_signal)
        signal.signal(signal.SIGINT, _on_signal)
    info = task_info(args.task)
    source = info["source"]
    if source not in TASK_CONFIGS:
        raise SystemExit(f"scratch_ppo: no zoo settings for source '{source}' of task '{args.task}'")
    cfg = task_config(source, args.variant, args.n_envs)
    kwargs = ppo_kwargs(cfg)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    command = " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]) if argv is None \
        else " ".join(shlex.quote(a) for a in ["scratch_ppo.py", *argv])

    have = (out / CURVE).exists()
    if have and not args.resume:
        raise SystemExit(f"scratch_ppo: {out} already holds a run ({CURVE}); pass --resume or another --out")
    resuming = args.resume and (out / CKPT).exists() and (out / VECNORM).exists() and have
    curve: dict[str, Any] = json.loads((out / CURVE).read_text()) if resuming else {}
    if resuming:
        for key in ("task", "seed"):
            if curve[key] != getattr(args, key):
                raise SystemExit(f"scratch_ppo: {out} is a run of {key} {curve[key]!r}, not {getattr(args, key)!r}")
        # curves written before --variant existed are zoo runs with their settings under "zoo"
        was = curve.get("settings") or {"variant": "zoo", **curve["zoo"]}
        for key, now in (("variant", args.variant), ("n_envs", cfg["n_envs"])):
            if was[key] != now:
                raise SystemExit(f"scratch_ppo: {out} is a run of {key} {was[key]!r}, not {now!r}")
    # a resumed invocation gets new env seeds, else it would replay the first one's episodes
    env_seed = args.seed + 100_003 * len(curve.get("invocations", []))
    venv = make_vec_env(lambda: TaskEnv(args.task), n_envs=cfg["n_envs"], seed=env_seed)
    gamma = cfg["ppo"].get("gamma", 0.99)
    if resuming:
        venv = VecNormalize.load(str(out / VECNORM), venv)
        venv.training, venv.norm_reward = True, True
        # the schedule is rebuilt from the settings rather than unpickled from the archive
        model = PPO.load(str(out / CKPT), env=venv, device="cpu",
                         custom_objects={"learning_rate": kwargs["learning_rate"]} if "learning_rate" in kwargs else None)
        # a kill between the checkpoint and the curve write: drop points past the checkpoint
        curve["points"] = [p for p in curve["points"] if p["steps"] <= model.num_timesteps]
        print(f"resumed {out} at {model.num_timesteps} steps", flush=True)
    else:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=gamma,
                            clip_obs=CLIP_OBS, epsilon=NORM_EPSILON)
        model = PPO("MlpPolicy", venv, seed=args.seed, device="cpu", verbose=0,
                    policy_kwargs=resolve_policy_kwargs(cfg["policy_kwargs"]), **kwargs)
        curve = {
            "kind": "scratch_ppo", "task": args.task, "source": source, "seed": args.seed,
            "family": info["family"], "obs_dim": info["obs_dim"],
            "algorithm": f"PPO (stable-baselines3) from scratch on the target, "
                         + (f"zoo settings of '{source}' ({cfg['zoo_key']})" if args.variant == "zoo"
                            else f"variant {args.variant} of train_ppo.VARIANTS['{source}']")
                         + ", VecNormalize obs+reward",
            "settings": {"variant": args.variant, "n_envs": cfg["n_envs"], "ppo": cfg["ppo"],
                         "policy_kwargs": cfg["policy_kwargs"],
                         "lr_schedule": cfg.get("lr_schedule", "constant"), "zoo_key": cfg["zoo_key"]},
            # the key curves had before --variant, kept for zoo runs (the same settings)
            **({"zoo": {"n_envs": cfg["n_envs"], "ppo": cfg["ppo"], "policy_kwargs": cfg["policy_kwargs"]}}
               if args.variant == "zoo" else {}),
            "eval": {"episodes": args.eval_episodes, "seed": args.eval_seed, "deterministic": True,
                     "max_steps": args.eval_max_steps or None,
                     "initial_states": f"lumos deploy --seed {args.eval_seed} --worlds {args.eval_episodes}: "
                                       f"world w from ({args.eval_seed}, {DEPLOY_TAG}, w)"},
            "eval_every": args.eval_every, "total_timesteps": args.total_timesteps,
            "points": [], "invocations": [], "status": "running", "steps": 0, "wall_s": 0.0,
        }
    curve["invocations"].append({
        "command": command, "start_steps": int(model.num_timesteps),
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": machine(),
    })
    print(f"task {args.task} (source {source}, variant {args.variant}, zoo {cfg['zoo_key']}), seed {args.seed}, "
          f"{args.total_timesteps} steps -> {out}", flush=True)

    cb = EvalCheckpointCallback(args, out, curve, venv, deadline)
    remaining = max(args.total_timesteps - model.num_timesteps, 0)
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=cb, reset_num_timesteps=not resuming)
    else:
        cb.init_callback(model)
    # the last point: the final step count unless an evaluation was just made there
    if not curve["points"] or curve["points"][-1]["steps"] != model.num_timesteps:
        if cb.stop_reason is None:
            cb.evaluate_and_save()
    status = "done" if cb.stop_reason is None and model.num_timesteps >= args.total_timesteps else "capped"
    cb.save(status)
    venv.close()
    print(f"{status} at {model.num_timesteps} steps ({cb.stop_reason or 'budget reached'}), "
          f"{cb.train_steps_per_s():.0f} train steps/s, curve {out / CURVE}", flush=True)
    return curve


if __name__ == "__main__":
    try:
        main()
    except TaskError as e:
        raise SystemExit(f"scratch_ppo: {e}") from None
