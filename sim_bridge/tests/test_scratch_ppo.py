"""scratch_ppo.py (PPO from scratch on a target) and lumos_bridge.gym_env.TaskEnv.

Tiny budgets: each training call is a few thousand env steps.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")
pytest.importorskip("mujoco")

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
sys.path.insert(0, str(SCRIPTS))

import scratch_ppo  # noqa: E402
from lumos_bridge.gym_env import TaskEnv  # noqa: E402
from lumos_bridge.tasks import make_transform, task_info  # noqa: E402


def test_task_env_is_the_transformed_target_with_the_source_reward():
    tgt, src = TaskEnv("rotated-swimmer"), TaskEnv("swimmer")
    try:
        ot, _ = tgt.reset(seed=3)
        os_, _ = src.reset(seed=3)
        transform = make_transform(task_info("rotated-swimmer"))
        np.testing.assert_allclose(ot, transform(os_), atol=1e-12)
        assert np.abs(ot - os_).max() > 0.1  # the target is not the source
        rng = np.random.default_rng(0)
        for _ in range(20):
            a = rng.uniform(-1, 1, 2).astype(np.float32)
            ot, rt, tet, trt, _ = tgt.step(a)
            os_, rs, tes, trs, _ = src.step(a)
            np.testing.assert_allclose(ot, transform(os_), atol=1e-10)
            assert rt == rs and tet == tes and trt == trs
        # the same seed replays the same episode, an unseeded reset starts another
        a0, _ = tgt.reset(seed=3)
        a1, _ = tgt.reset()
        b0, _ = tgt.reset(seed=3)
        np.testing.assert_array_equal(a0, b0)
        assert np.abs(a0 - a1).max() > 0
    finally:
        tgt.close()
        src.close()


def test_task_env_returns_the_terminal_observation_at_truncation():
    env = TaskEnv("rotated-swimmer")
    env.sim.base.max_episode_steps = 5  # the physics simulator under the transform truncates
    try:
        env.reset(seed=0)
        for t in range(5):
            obs, _, te, tr, _ = env.step(np.zeros(2, np.float32))
        assert tr and not te
        np.testing.assert_array_equal(obs, env.sim.final_obs[0])
    finally:
        env.close()


def _curve(out: Path) -> dict:
    return json.loads((out / "curve.json").read_text())


def test_smoke_writes_a_curve_with_evaluations_at_the_checkpoints(tmp_path: Path):
    out = tmp_path / "rs"
    curve = scratch_ppo.main(["--task", "rotated-swimmer", "--smoke", "--out", str(out)])
    on_disk = _curve(out)
    assert on_disk["status"] == "done" and curve["status"] == "done"
    assert on_disk["source"] == "swimmer" and on_disk["zoo"]["n_envs"] == 4
    steps = [p["steps"] for p in on_disk["points"]]
    assert steps[0] == 0 and steps == sorted(steps) and len(set(steps)) == len(steps)
    assert steps[-1] == on_disk["steps"] >= 2048
    for p in on_disk["points"]:
        assert np.isfinite(p["return_mean"]) and len(p["returns"]) == 1 and p["lengths"] == [50]
    assert (out / "checkpoint.zip").stat().st_size > 0 and (out / "vecnormalize.pkl").stat().st_size > 0
    assert on_disk["invocations"][0]["machine"]["cores"] >= 1


def test_cap_then_refuse_then_resume_continues_the_curve(tmp_path: Path):
    out = tmp_path / "rh"
    common = ["--task", "rotated-halfcheetah", "--eval-every", "512", "--eval-episodes", "2",
              "--eval-max-steps", "20", "--out", str(out)]
    first = scratch_ppo.main([*common, "--total-timesteps", "100000", "--max-minutes", "0.01"])
    assert first["status"] == "capped" and first["steps"] < 100000
    with pytest.raises(SystemExit, match="already holds a run"):
        scratch_ppo.main([*common, "--total-timesteps", "1024"])
    with pytest.raises(SystemExit, match="is a run of seed"):
        scratch_ppo.main([*common, "--total-timesteps", "1024", "--resume", "--seed", "5"])
    second = scratch_ppo.main([*common, "--total-timesteps", "1536", "--resume"])
    assert second["status"] == "done" and second["steps"] >= 1536
    assert len(second["invocations"]) == 2
    assert second["invocations"][1]["start_steps"] == first["checkpoint_steps"]
    steps = [p["steps"] for p in second["points"]]
    assert steps == sorted(steps) and len(set(steps)) == len(steps) and steps[0] == 0
    assert {p["invocation"] for p in second["points"]} == {0, 1}


def test_sigterm_saves_and_exits_cleanly(tmp_path: Path):
    out = tmp_path / "sig"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(
        [sys.executable, str(SCRIPTS / "scratch_ppo.py"), "--task", "rotated-halfcheetah",
         "--total-timesteps", "1000000", "--eval-every", "100000", "--eval-episodes", "1",
         "--eval-max-steps", "10", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        deadline = time.time() + 120
        while not (out / "curve.json").exists():  # the step-0 evaluation has been written
            assert proc.poll() is None, proc.stdout.read()
            assert time.time() < deadline, "no curve.json after 120 s"
            time.sleep(0.2)
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        text, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, text
    curve = _curve(out)
    assert curve["status"] == "capped" and 0 < curve["checkpoint_steps"] < 1000000, text
    assert "signal 15" in text


def test_unknown_task_is_one_line_error(capsys):
    with pytest.raises(SystemExit):
        scratch_ppo.parse_args(["--task", "no-such-task"])
    assert "unknown task 'no-such-task'" in capsys.readouterr().err


def test_variant_takes_train_ppo_settings_and_resumes_only_the_same_variant(tmp_path: Path):
    """--variant tianshou-256 on rotated-ant: train_ppo.task_config('ant', 'tianshou-256') as
    train_ppo.py applies it (16 envs x 128 steps, 256x256 ReLU, log_std -1, linear lr)."""
    out = tmp_path / "ra"
    common = ["--task", "rotated-ant", "--variant", "tianshou-256", "--eval-every", "2048",
              "--eval-episodes", "1", "--eval-max-steps", "10", "--out", str(out)]
    first = scratch_ppo.main([*common, "--total-timesteps", "8192", "--max-minutes", "0.001"])
    assert first["status"] == "capped" and first["steps"] < 8192
    s = _curve(out)["settings"]
    assert s["variant"] == "tianshou-256" and s["n_envs"] == 16 and s["lr_schedule"] == "linear"
    assert s["ppo"]["n_steps"] == 128 and s["ppo"]["vf_coef"] == 0.25 and s["policy_kwargs"]["log_std_init"] == -1.0
    assert "zoo" not in _curve(out) and "tianshou-256" in first["algorithm"]
    with pytest.raises(SystemExit, match="is a run of variant 'tianshou-256', not 'zoo'"):
        scratch_ppo.main([*common[:2], *common[4:], "--total-timesteps", "8192", "--resume"])
    # the resumed run ends after one 16 x 128 rollout and its update, the last of the run:
    # the linear schedule has annealed the optimiser's learning rate to 0 there
    second = scratch_ppo.main([*common, "--total-timesteps", str(first["steps"] + 2048), "--resume"])
    assert second["status"] == "done" and len(second["invocations"]) == 2
    assert second["steps"] == first["steps"] + 2048
    model = scratch_ppo.PPO.load(str(out / "checkpoint.zip"), device="cpu")
    assert model.n_envs == 16 and model.n_steps == 128 and model.vf_coef == 0.25 and model.max_grad_norm == 0.5
    assert model.policy.log_std.detach().numpy() == pytest.approx(np.full(8, -1.0), abs=0.1)
    layers = [m for m in model.policy.mlp_extractor.policy_net]
    assert [m.out_features for m in layers if hasattr(m, "out_features")] == [256, 256]
    assert any(isinstance(m, scratch_ppo.torch.nn.ReLU) for m in layers)
    assert model.lr_schedule(1.0) == pytest.approx(3e-4) and model.lr_schedule(0.25) == pytest.approx(7.5e-5)
    assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(0.0, abs=1e-12)


def test_unknown_variant_is_one_line_error(capsys):
    with pytest.raises(SystemExit):
        scratch_ppo.parse_args(["--task", "rotated-swimmer", "--variant", "tianshou-256"])
    assert "not defined for source task swimmer" in capsys.readouterr().err
    assert scratch_ppo.parse_args(["--task", "rotated-ant", "--variant", "tianshou-256"]).variant == "tianshou-256"
