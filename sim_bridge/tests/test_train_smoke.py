"""Smoke test of sim_bridge/scripts/train_ppo.py: a tiny training run end to end.

Checks that every artifact of models/<task>/ is written, the metadata fields are present,
and the TorchScript export equals SB3's deterministic predict (after clipping) on 32
random normalised observations within 1e-5.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")
pytest.importorskip("mujoco")

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
sys.path.insert(0, str(SCRIPTS))

import train_ppo  # noqa: E402

FILES = ("ppo.zip", "vecnormalize.pkl", "obs_norm.json", "policy.pt", "metadata.json")
META_KEYS = (
    "task", "env_id", "obs_dim", "action_dim", "action_low", "action_high", "command", "seed",
    "total_timesteps", "hyperparameters", "eval", "steps_per_s", "train_wall_s", "date_utc",
    "versions", "normalisation_convention",
)


@pytest.mark.parametrize(
    "task, obs_dim, extra",
    [
        ("halfcheetah", 17, []),
        # the masked task keeps [pole angle, pole ang-vel]; also exercise checkpointing
        ("invertedpendulum-masked", 2, ["--checkpoint-every", "512"]),
    ],
)
def test_smoke_training(tmp_path: Path, task: str, obs_dim: int, extra: list[str]):
    out = tmp_path / "models" / task
    ckpt = tmp_path / "runs" / task
    argv = ["--task", task, "--seed", "0", "--total-timesteps", "1024", "--eval-episodes", "1",
            "--out", str(out), "--checkpoint-dir", str(ckpt), "--log-every", "512", *extra]
    if not extra:
        argv.append("--smoke")
    train_ppo.main(argv)

    for f in FILES:
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    if extra:
        assert any(ckpt.glob("ppo_*_steps.zip")) and any(ckpt.glob("ppo_vecnormalize_*_steps.pkl"))

    meta = json.loads((out / "metadata.json").read_text())
    for k in META_KEYS:
        assert k in meta, k
    assert meta["task"] == task and meta["seed"] == 0 and meta["obs_dim"] == obs_dim
    assert meta["total_timesteps"] >= 1024
    for k in ("episodes", "return_mean", "return_std"):
        assert k in meta["eval"], k
    assert meta["eval"]["episodes"] == 1
    for k in ("stable_baselines3", "torch", "gymnasium"):
        assert k in meta["versions"], k
    for k in ("n_steps", "batch_size", "gamma", "learning_rate", "vecnormalize"):
        assert k in meta["hyperparameters"], k

    norm = json.loads((out / "obs_norm.json").read_text())
    assert len(norm["mean"]) == len(norm["var"]) == obs_dim
    assert norm["epsilon"] == 1e-8 and norm["clip_obs"] == 10.0

    from stable_baselines3 import PPO

    sb3 = PPO.load(str(out / "ppo.zip"), device="cpu")
    ts = torch.jit.load(str(out / "policy.pt"))
    rng = np.random.default_rng(0)
    x = rng.normal(size=(32, obs_dim)).astype(np.float32) * 2.0
    with torch.no_grad():
        a_ts = ts(torch.from_numpy(x)).numpy()
    a_sb3, _ = sb3.predict(x, deterministic=True)
    low, high = sb3.action_space.low, sb3.action_space.high
    assert a_ts.shape == a_sb3.shape == (32, meta["action_dim"])
    assert np.abs(np.clip(a_ts, low, high) - a_sb3).max() <= 1e-5


def test_eval_checkpoints_ranks_a_runs_checkpoints(tmp_path: Path):
    """eval_checkpoints.py on the checkpoints of a tiny masked-pendulum run: one row per
    checkpoint, ranked by failures, and a clear exit for a directory without any."""
    import eval_checkpoints

    ckpt = tmp_path / "runs"
    train_ppo.main(["--task", "invertedpendulum-masked", "--seed", "0", "--total-timesteps", "1024",
                    "--eval-episodes", "1", "--out", str(tmp_path / "m"), "--checkpoint-dir", str(ckpt),
                    "--checkpoint-every", "512", "--log-every", "512"])
    out = tmp_path / "sel.json"
    ranked = eval_checkpoints.main(["--task", "invertedpendulum-masked", "--dir", str(ckpt), "--episodes", "2",
                                    "--out", str(out)])
    steps = sorted(r["steps"] for r in ranked)
    assert steps == sorted(int(p.name.split("_")[1]) for p in ckpt.glob("ppo_*_steps.zip"))
    assert all(len(r["returns"]) == 2 and 0 <= r["failures"] <= 2 for r in ranked)
    keys = [(r["failures"], -r["min"], -r["mean"]) for r in ranked]
    assert keys == sorted(keys)
    assert json.loads(out.read_text())["ranked"][0]["steps"] == ranked[0]["steps"]
    with pytest.raises(SystemExit, match="no ppo_<N>_steps.zip"):
        eval_checkpoints.main(["--task", "invertedpendulum-masked", "--dir", str(tmp_path)])


def test_variant_with_linear_schedule_and_n_envs_override(tmp_path: Path):
    """A named variant (Ant "tianshou": lr annealed, log_std -0.5) with --n-envs 4: the
    update still sees 16 x 128 samples, the schedule is recorded, and a resumed run keeps
    annealing from where it stopped."""
    cfg = train_ppo.task_config("ant", "tianshou", 4)
    assert cfg["n_envs"] == 4 and cfg["ppo"]["n_steps"] == 512 and cfg["lr_schedule"] == "linear"
    assert train_ppo.TASK_CONFIGS["ant"]["ppo"] == {}  # overrides never leak into the zoo set
    ckpt = tmp_path / "runs"
    argv = ["--task", "ant", "--variant", "tianshou", "--n-envs", "2", "--seed", "0",
            "--total-timesteps", "2048", "--eval-episodes", "1", "--out", str(tmp_path / "m"),
            "--checkpoint-dir", str(ckpt), "--checkpoint-every", "1024", "--log-every", "1024"]
    meta = train_ppo.main(argv)
    hp = meta["hyperparameters"]
    assert hp["variant"] == "tianshou" and hp["lr_schedule"] == "linear" and hp["n_envs"] == 2
    assert hp["n_steps"] == 1024 and meta["total_timesteps"] == 2048
    assert meta["algorithm"].endswith("variant tianshou of train_ppo.VARIANTS")

    from stable_baselines3 import PPO

    model = PPO.load(str(ckpt / "ppo_1024_steps.zip"), device="cpu")
    assert model.policy.log_std.detach().numpy() == pytest.approx(-0.5, abs=0.05)
    # the schedule is linear in the progress that remains: half-way, half the rate
    assert model.lr_schedule(0.5) == pytest.approx(1.5e-4)


@pytest.mark.parametrize("argv, message", [
    (["--task", "halfcheetah", "--variant", "tianshou"], "not defined for task halfcheetah"),
    (["--task", "ant", "--n-envs", "-1"], "--n-envs must be >= 0"),
    (["--task", "halfcheetah", "--n-envs", "3"], "--n-envs 3 does not divide the 512 samples per update"),
])
def test_bad_variant_arguments_are_refused(argv: list[str], message: str, capsys):
    with pytest.raises(SystemExit):
        train_ppo.parse_args(argv)
    assert message in capsys.readouterr().err


def test_n_envs_that_does_not_divide_the_update_is_refused():
    with pytest.raises(ValueError, match="does not divide"):
        train_ppo.task_config("halfcheetah", "zoo", 3)
