"""End-to-end calibration: the real `lumos` binary, real simulator processes, real iceoryx2
shared memory, real MuJoCo physics and a real faer fit. Nothing is mocked.

Run with `make test` (or `LUMOS_BIN=target/release/lumos .venv/bin/python -m pytest tests`).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from _helpers import BIN, ROOT, assert_balanced, calibrate_json, lumos, one_line_error


# --- calibration recovers the ground truth ------------------------------------------------

def test_rotated_swimmer_recovers_the_rotation(tmp_path):
    # Budget: horizon 40 (40 equations for 9 unknowns per row), 2000 target and 10000
    # (free) source rollouts, seed 1. The run is deterministic (seeded actions and initial
    # states), measured 0.092; seeds 0-4 gave 0.181, 0.092, 0.059, 0.227, 0.093 — a single
    # random sequence is sometimes badly conditioned, see docs/CALIBRATION.md. Tolerance 0.2
    # leaves room for float differences across machines while still failing the identity
    # map or a wrong rotation sign by > 0.5 (the rotation's off-diagonal is sin 45° = 0.71).
    out = tmp_path / "map.json"
    r = calibrate_json("--task", "rotated-swimmer", "--rollouts", "2000",
                       "--source-rollouts", "10000", "--horizon", "40", "--seed", "1",
                       "--out", str(out))
    assert r["task"] == "rotated-swimmer" and r["method"] == "lin"
    assert r["target_samples"] == 2000 * 40
    assert r["target"]["rollouts"] == 2000
    assert r["undo_error_max"] is not None and r["undo_error_max"] < 0.2, r
    assert r["rank"] == r["unknowns"] == 9
    assert_balanced(r)
    saved = json.loads(out.read_text())
    assert saved["task"] == "rotated-swimmer" and saved["d_t"] == 8 and saved["d_s"] == 8
    assert saved["target_samples"] == r["target_samples"]


def test_fusion_halfcheetah_recovers_the_sensor_sum(tmp_path):
    # 10 sensors per coordinate make the target features span only an 18-dimensional
    # affine subspace, so U* is not unique and only its identified part can be compared:
    # seeds 0-4 at this budget measured 0.49, 0.24, 0.30, 0.20, 0.47 (this one: seed 3), so
    # the bound is 0.6. Because that part alone is a weak check, the map is also judged where
    # it matters: lifted fresh target observations against the true source observations
    # (measured per-dimension rms error <= 0.08 of that dimension's spread; a zero or
    # unrelated map scores >= 1).
    out = tmp_path / "m.json"
    r = calibrate_json("--task", "fusion-halfcheetah", "--rollouts", "400",
                       "--source-rollouts", "2000", "--seed", "3", "--sims", "2",
                       "--out", str(out))
    assert r["d_t"] == 170 and r["d_s"] == 17
    assert r["rank"] < r["unknowns"], "fusion is rank-deficient by construction"
    assert r["condition_number"] == "inf"
    assert r["undo_error_max"] < 0.6, r
    assert r["target_samples"] == 400 * r["horizon"]
    assert_balanced(r)

    from lumos_bridge.tasks import make_simulator
    m = json.loads(out.read_text())
    a, b = np.asarray(m["a"]), np.asarray(m["b"])
    src = make_simulator("fusion-halfcheetah", "source", 1)
    tgt = make_simulator("fusion-halfcheetah", "target", 1)
    act = np.random.default_rng(5).uniform(src.act_low, src.act_high, (60, src.act_dim))
    seeds = [(99, 7, 0, i) for i in range(16)]  # same seeds: same states in both roles
    phi_s, phi_t = src.open_loop(act, seeds, 60), tgt.open_loop(act, seeds, 60)
    err = phi_t @ a.T + b - phi_s
    rel = np.sqrt((err ** 2).mean(axis=(0, 1))) / phi_s.std(axis=(0, 1))
    assert rel.max() < 0.5, rel


def test_user_target_env_is_calibrated_without_ground_truth(tmp_path):
    out = tmp_path / "user.json"
    r = calibrate_json("--target-env", "lumos_bridge.examples.user_target:make_env",
                       "--source", "halfcheetah", "--rollouts", "300",
                       "--source-rollouts", "3000", "--horizon", "60", "--out", str(out))
    assert r["task"] == "user:lumos_bridge.examples.user_target:make_env"
    assert r["undo_error_max"] is None  # no ground truth is known to lumos
    assert_balanced(r)
    # Verification only, here in the test: the example module knows its own map.
    from lumos_bridge.examples.user_target import true_undo
    a_star, _ = true_undo()
    a_hat = np.asarray(json.loads(out.read_text())["a"])
    assert np.abs(a_hat - a_star).max() < 0.5
    # The permutation must be recovered: the largest entry of each row is the right one.
    assert (np.abs(a_hat).argmax(axis=1) == np.abs(a_star).argmax(axis=1)).all()


def test_nan_batches_are_rejected_and_counted(tmp_path):
    r = calibrate_json("--target-env", "lumos_bridge.examples.nan_target:make_env",
                       "--source", "halfcheetah", "--rollouts", "64", "--chunk-worlds", "8",
                       "--horizon", "20", "--source-rollouts", "64",
                       "--out", str(tmp_path / "nan.json"))
    t = r["target"]
    assert t["rejected"]["nonfinite"] > 0
    assert t["accumulated"] + t["rejected"]["nonfinite"] == t["sent"] == t["received"] == 64 * 20
    assert r["target_samples"] == t["accumulated"]
    assert_balanced(r)


def test_more_simulators_give_the_same_statistics(tmp_path):
    # Rollout i of job j always draws its initial state from (seed, role, j, i), so the
    # fitted map must not depend on how the work was spread over processes and chunks.
    common = ["--task", "rotated-halfcheetah", "--rollouts", "96", "--horizon", "30", "--seed", "3"]
    a = calibrate_json(*common, "--sims", "1", "--chunk-worlds", "96", "--out", str(tmp_path / "a.json"))
    b = calibrate_json(*common, "--sims", "3", "--chunk-worlds", "7", "--out", str(tmp_path / "b.json"))
    ma = np.asarray(json.loads((tmp_path / "a.json").read_text())["a"])
    mb = np.asarray(json.loads((tmp_path / "b.json").read_text())["a"])
    assert a["target_samples"] == b["target_samples"] == 96 * 30
    # Summation order differs across chunkings, so agreement is to float rounding of the
    # sums amplified by the condition number, not bit-exact.
    np.testing.assert_allclose(ma, mb, rtol=0, atol=1e-6 * max(1.0, a["condition_number"] ** 0.5))


def test_source_anchored_sequences_from_the_shipped_policy(tmp_path):
    # The action sequence is one rollout of models/swimmer's PPO policy in the source task;
    # measured 0.136 at this budget (seed 0) with a better-conditioned design than random
    # sequences give (lambda_min 5e-5 vs ~2e-6): tolerance 0.3, the identity map is 0.71 off.
    r = calibrate_json("--task", "rotated-swimmer", "--actions", "source", "--rollouts", "1000",
                       "--source-rollouts", "5000", "--horizon", "40",
                       "--out", str(tmp_path / "s.json"))
    assert r["actions"] == "source"
    assert r["undo_error_max"] < 0.3, r
    assert_balanced(r)


def test_many_source_anchored_sequences_do_not_deadlock(tmp_path):
    # 300 policy rollouts over 2 simulators: the runtime keeps a few in flight per simulator
    # (sending all at once deadlocked from ~24 sequences on: the job service's back-pressure
    # against a simulator blocked on answers nobody read). Each sequence is its own
    # policy rollout (distinct seeds), so the sequences differ.
    out = tmp_path / "m.json"
    r = calibrate_json("--task", "rotated-swimmer", "--actions", "source", "--sequences", "300",
                       "--rollouts", "2", "--source-rollouts", "2", "--horizon", "6", "--sims", "2",
                       "--out", str(out), timeout=180)
    assert r["actions"] == "source" and r["sequences"] == 300
    assert r["target_samples"] == 300 * 2 * 6
    assert_balanced(r)


def test_extreme_sequences_calibrate_resume_and_refuse_another_plan(tmp_path):
    # Bang-bang sequences (every action at a corner of the box) excite the swimmer harder
    # than uniform ones: at this budget (seed 1) lambda_min 4.1e-4 against 2.0e-5 for
    # --actions random, undo error 0.098 against 0.165. The assertion keeps a wide margin
    # on both (a float-level difference across machines must not fail it) while still
    # failing a plan that silently fell back to uniform actions (lambda_min 20x lower).
    common = ["--task", "rotated-swimmer", "--rollouts", "500", "--source-rollouts", "4000",
              "--horizon", "40", "--seed", "1"]
    ck = tmp_path / "e.ck"
    ext = calibrate_json(*common, "--actions", "extreme", "--checkpoint", str(ck), "--out", str(tmp_path / "e.json"))
    rnd = calibrate_json(*common, "--actions", "random", "--out", str(tmp_path / "r.json"))
    assert ext["actions"] == "extreme" and rnd["actions"] == "random"
    assert ext["undo_error_max"] < 0.2, ext
    assert ext["lambda_min"] > 5 * rnd["lambda_min"], (ext["lambda_min"], rnd["lambda_min"])
    assert_balanced(ext)
    # resuming regenerates the seeded sequences and checks them against the checkpoint's
    again = calibrate_json(*common, "--actions", "extreme", "--resume", str(ck), "--out", str(tmp_path / "e2.json"))
    assert again["target_samples"] == ext["target_samples"] and again["carried_over"] is not None
    line = one_line_error(lumos("calibrate", *common, "--actions", "mixed", "--resume", str(ck),
                                "--out", str(tmp_path / "m.json")))
    assert "--actions" in line and '"extreme"' in line and '"mixed"' in line


def test_mixed_sequences_alternate_random_and_extreme(tmp_path):
    # Sequence 0 of --actions mixed is sequence 0 of --actions random (same seed), so a
    # one-sequence mixed run is the random run, sample for sample.
    common = ["--task", "rotated-swimmer", "--rollouts", "200", "--source-rollouts", "400",
              "--horizon", "20", "--seed", "2"]
    mixed = calibrate_json(*common, "--actions", "mixed", "--out", str(tmp_path / "m.json"))
    rnd = calibrate_json(*common, "--actions", "random", "--out", str(tmp_path / "r.json"))
    assert mixed["actions"] == "mixed"
    assert json.loads((tmp_path / "m.json").read_text())["a"] == json.loads((tmp_path / "r.json").read_text())["a"]
    two = calibrate_json(*common, "--actions", "mixed", "--sequences", "2", "--out", str(tmp_path / "m2.json"))
    assert two["sequences"] == 2 and two["target_samples"] == 2 * mixed["target_samples"]


def test_unknown_action_plan_in_a_config_names_the_choices(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text('{"task": "rotated-swimmer", "actions": "bang"}')
    line = one_line_error(lumos("calibrate", "--config", str(cfg)))
    assert "field `actions`" in line and '"bang"' in line and '"extreme"' in line and '"mixed"' in line


def _models_copy(tmp_path: Path, policy_bytes: bytes | None) -> dict:
    models = tmp_path / "models"
    shutil.copytree(ROOT / "models/tasks", models / "tasks")
    if policy_bytes is not None:
        (models / "swimmer").mkdir()
        shutil.copy(ROOT / "models/swimmer/obs_norm.json", models / "swimmer")
        (models / "swimmer/policy.pt").write_bytes(policy_bytes)
    return {"LUMOS_MODELS_DIR": str(models), "LUMOS_TASKS_DIR": str(models / "tasks")}


def test_source_actions_without_a_policy(tmp_path):
    res = lumos("calibrate", "--task", "rotated-swimmer", "--actions", "source", "--rollouts", "4",
                env=_models_copy(tmp_path, None))
    line = one_line_error(res)
    assert "needs a trained source policy" in line and "swimmer/policy.pt" in line


def test_source_actions_with_a_corrupt_policy(tmp_path):
    res = lumos("calibrate", "--task", "rotated-swimmer", "--actions", "source", "--rollouts", "4",
                env=_models_copy(tmp_path, b"not a torchscript archive"))
    line = one_line_error(res)
    assert "cannot load TorchScript policy" in line and "policy.pt" in line


def test_killed_simulator_is_replaced_without_losing_or_double_counting(tmp_path):
    # kill -9 one of three simulators mid-run: its unfinished chunks are re-issued to the
    # others with the same seeds, so the run ends with exactly the samples and (to float
    # summation order) the map of a fault-free run.
    import signal
    import time
    common = ["--task", "rotated-halfcheetah", "--rollouts", "1200", "--source-rollouts", "1200",
              "--horizon", "40", "--chunk-worlds", "40", "--seed", "4", "--json"]
    ref = calibrate_json(*common[:-1], "--sims", "3", "--threads", "1", "--out", str(tmp_path / "ref.json"))
    ckpt = tmp_path / "hurt.ckpt"  # appears once the first chunk is in: sampling has begun
    proc = subprocess.Popen([str(BIN), "calibrate", *common, "--sims", "3", "--threads", "1",
                             "--out", str(tmp_path / "hurt.json"), "--checkpoint", str(ckpt),
                             "--checkpoint-every", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    victim = None
    deadline = time.monotonic() + 60
    while victim is None and time.monotonic() < deadline:
        out = subprocess.run(["pgrep", "-P", str(proc.pid), "-f", "lumos_bridge.sim"],
                             capture_output=True, text=True).stdout.split()
        if len(out) == 3:
            victim = int(sorted(out)[1])
        time.sleep(0.05)
    assert victim is not None, "simulators did not start"
    # Kill only once sampling is under way (every simulator then holds chunks): a fixed
    # delay killed it during start-up on a loaded machine, which is a different fault.
    while not ckpt.exists() and time.monotonic() < deadline + 120 and proc.poll() is None:
        time.sleep(0.02)
    assert ckpt.exists(), "no chunk completed"
    os.kill(victim, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr
    hurt = json.loads(stdout)
    assert len(hurt["dead_simulators"]) == 1, hurt["dead_simulators"]
    assert hurt["target"]["reissued_chunks"] + hurt["source_accounting"]["reissued_chunks"] >= 1
    assert hurt["target_samples"] == ref["target_samples"] == 1200 * 40
    assert hurt["source_samples"] == ref["source_samples"]
    assert_balanced(hurt)
    a = np.asarray(json.loads((tmp_path / "ref.json").read_text())["a"])
    b = np.asarray(json.loads((tmp_path / "hurt.json").read_text())["a"])
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-6 * max(1.0, ref["condition_number"] ** 0.5))


def test_tasks_lists_every_builtin_task():
    res = lumos("tasks", "--json")
    assert res.returncode == 0, res.stderr
    names = {t["name"] for t in json.loads(res.stdout)}
    for fam in ("rotated", "fusion"):
        for src in ("swimmer", "halfcheetah", "walker2d", "ant"):
            assert f"{fam}-{src}" in names


# --- bad input: one clear line, exit code 2, nothing half-done -----------------------------

def test_unknown_task():
    line = one_line_error(lumos("calibrate", "--task", "rotated-nope", "--rollouts", "10"))
    assert "unknown task 'rotated-nope'" in line and "rotated-swimmer" in line


@pytest.mark.parametrize("spec", ["nocolon", "pkg.mod:", ":make_env", "a..b:f"])
def test_malformed_target_env(spec):
    line = one_line_error(lumos("calibrate", "--target-env", spec, "--source", "halfcheetah"))
    assert "--target-env must look like pkg.module:make_env" in line and spec in line


def test_target_env_module_missing():
    line = one_line_error(lumos("calibrate", "--target-env", "no_such_module_xyz:make_env",
                                "--source", "halfcheetah", "--rollouts", "4"))
    assert "simulator 0" in line and "no_such_module_xyz" in line


def test_target_env_without_source():
    line = one_line_error(lumos("calibrate", "--target-env", "a.b:c"))
    assert "needs --source" in line


def test_obs_dim_mismatch(tmp_path):
    # A task file that claims the wrong target dimension: the simulator refuses it (or,
    # had it accepted it, its HELLO would disagree) and the run stops before any job.
    tasks = tmp_path / "tasks"
    shutil.copytree(ROOT / "models/tasks", tasks)
    spec = json.loads((tasks / "rotated-swimmer.json").read_text())
    spec["obs_dim"] = 9
    spec["ground_truth_undo"]["cols"] = 9
    (tasks / "rotated-swimmer.json").write_text(json.dumps(spec))
    res = lumos("calibrate", "--task", "rotated-swimmer", "--rollouts", "4",
                env={"LUMOS_TASKS_DIR": str(tasks)})
    line = one_line_error(res)
    assert "obs_dim" in line and "(8)" in line and "rotated-swimmer.json" in line


def lifted_rel_error(task: str, m: dict) -> np.ndarray:
    """Per-dimension RMS error of the map on fresh target observations (same seeds in both
    roles, so the same states), over each source dimension's spread."""
    from lumos_bridge.tasks import make_simulator
    a, b = np.asarray(m["a"]), np.asarray(m["b"])
    src = make_simulator(task, "source", 1)
    tgt = make_simulator(task, "target", 1)
    act = np.random.default_rng(5).uniform(src.act_low, src.act_high, (60, src.act_dim))
    seeds = [(99, 7, 0, i) for i in range(16)]
    phi_s, phi_t = src.open_loop(act, seeds, 60), tgt.open_loop(act, seeds, 60)
    err = phi_t @ a.T + b - phi_s
    return np.sqrt((err ** 2).mean(axis=(0, 1))) / phi_s.std(axis=(0, 1))


def test_target_on_source_fits_fusion_from_a_short_horizon(tmp_path):
    # --regress target-on-source solves for the forward map (18 unknowns per target row)
    # and inverts it, so 24 equations are well-posed where the paper's direction has 171
    # unknowns per row (it is then underdetermined and only its minimum-norm solution is
    # left; on Fusion that happens to work too, both measured 0.041 here). 400 x 24 =
    # 9,600 target samples.
    out = tmp_path / "m.json"
    r = calibrate_json("--task", "fusion-halfcheetah", "--rollouts", "400", "--horizon", "24",
                       "--source-rollouts", "2000", "--seed", "3", "--sims", "2",
                       "--regress", "target-on-source", "--out", str(out))
    assert r["regress"] == "target-on-source" and r["forward_rank"] == 17
    assert r["unknowns"] == 18 and r["rank"] == 18 and r["equations"] == 24
    assert r["target_samples"] == 400 * 24
    assert_balanced(r)
    m = json.loads(out.read_text())
    assert m["diagnostics"]["forward_rank"] == 17
    rel = lifted_rel_error("fusion-halfcheetah", m)
    assert rel.max() < 0.2, rel


def test_a_checkpoint_is_refitted_in_the_other_direction_without_new_samples(tmp_path):
    # The regression direction is a fit-only setting: --resume of a finished run refits
    # the same samples, so the two directions can be compared on identical data.
    ck, fwd, rev = tmp_path / "c.ck", tmp_path / "f.json", tmp_path / "r.json"
    common = ["--task", "rotated-swimmer", "--rollouts", "500", "--source-rollouts", "4000",
              "--horizon", "40", "--seed", "1"]
    a = calibrate_json(*common, "--checkpoint", str(ck), "--out", str(fwd))
    b = calibrate_json(*common, "--resume", str(ck), "--regress", "target-on-source", "--out", str(rev))
    assert a["regress"] == "source-on-target" and "forward_rank" not in a
    assert b["regress"] == "target-on-source" and b["forward_rank"] == 8
    assert b["target_samples"] == a["target_samples"] == 500 * 40
    assert b["carried_over"] is not None and b["sampling_s"] < a["sampling_s"] + 1.0
    for r in (a, b):
        assert r["undo_error_max"] < 0.3, r
    assert json.loads(fwd.read_text())["a"] != json.loads(rev.read_text())["a"]


def test_regress_errors_are_one_line(tmp_path):
    line = one_line_error(lumos("calibrate", "--task", "polar-halfcheetah", "--method", "mlp",
                                "--regress", "target-on-source"))
    assert "--regress is for --method lin" in line
    cfg = tmp_path / "c.json"
    cfg.write_text('{"task": "rotated-swimmer", "regress": "sideways"}')
    line = one_line_error(lumos("calibrate", "--config", str(cfg)))
    assert "field `regress`" in line and "sideways" in line


def test_unknown_config_key(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text('{"task": "rotated-swimmer", "rollout": 5}')
    line = one_line_error(lumos("calibrate", "--config", str(cfg)))
    assert "unknown field `rollout`" in line and str(cfg) in line


@pytest.mark.parametrize("flags,needle", [
    (["--sims", "0"], "--sims must be in 1..=64"),
    (["--rollouts", "0"], "--rollouts must be at least 1"),
    (["--ridge=-1"], "--ridge must be"),
])
def test_out_of_range_flags(flags, needle):
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", *flags))
    assert needle in line


# --- anytime calibration (--tolerance) ----------------------------------------------------

def test_anytime_stops_early_with_a_bound_that_covers_the_error(tmp_path):
    # Budget 600 rollouts of 40 steps, looks every 100 (20 groups of 5 rollouts), seed 0:
    # the run of docs/results/anytime/rotated-swimmer.json, which stops at the second look
    # (bound 2.07 <= 2.5, true error 0.81). The ground truth only scores the bound.
    out = tmp_path / "map.json"
    r = calibrate_json("--task", "rotated-swimmer", "--rollouts", "600",
                       "--source-rollouts", "2000", "--horizon", "40", "--seed", "0",
                       "--tolerance", "2.5", "--check-every", "100", "--out", str(out))
    a = r["anytime"]
    assert a["stopped_early"] is True, a
    assert a["bound"] <= 2.5 < a["looks"][0]["bound"], a
    assert a["target_samples_budget"] == 600 * 40
    # exactly the looks' samples, counted once
    assert a["target_samples_used"] == r["target_samples"] == a["looks_made"] * 100 * 40
    assert a["target_samples_used"] < a["target_samples_budget"]
    assert r["target"]["rollouts"] == a["looks_made"] * 100
    assert a["looks_planned"] == 6 and a["groups"] == 20
    assert a["true_error"] == r["undo_error_max"] and a["covered"] is True, a
    assert [l["target_rollouts_per_sequence"] for l in a["looks"]] == [100 * (i + 1) for i in range(a["looks_made"])]
    assert_balanced(r)
    saved = json.loads(out.read_text())
    assert saved["target_samples"] == a["target_samples_used"]


def test_anytime_at_tolerance_zero_spends_the_budget_and_fits_the_same_map(tmp_path):
    # Rollout i has the same seed however the rollouts are chunked, so an anytime run that
    # never stops fits the same statistics as a plain run (up to summation order).
    common = ["--task", "rotated-swimmer", "--rollouts", "400", "--source-rollouts", "2000",
              "--horizon", "40", "--seed", "3"]
    plain = calibrate_json(*common, "--out", str(tmp_path / "plain.json"))
    r = calibrate_json(*common, "--tolerance", "0", "--groups", "10", "--check-every", "100",
                       "--out", str(tmp_path / "any.json"))
    a = r["anytime"]
    assert a["stopped_early"] is False and a["looks_made"] == a["looks_planned"] == 4
    assert a["target_samples_used"] == a["target_samples_budget"] == plain["target_samples"]
    assert abs(r["undo_error_max"] - plain["undo_error_max"]) < 1e-9 * plain["undo_error_max"]
    # the bound shrinks as the looks add rollouts
    b = [l["bound"] for l in a["looks"]]
    assert b[-1] < b[0], b
    assert "anytime" not in plain


def test_anytime_coverage_script_runs_seeds_side_by_side_with_extra_flags(tmp_path):
    # sim_bridge/scripts/anytime_coverage.py with a tiny budget: two seeds at once, the noise-weighted fit.
    out = tmp_path / "cov.json"
    subprocess.run([sys.executable, str(ROOT / "sim_bridge/scripts/anytime_coverage.py"), "--task", "rotated-swimmer",
                    "--rollouts", "100", "--source-rollouts", "400", "--horizon", "40", "--tolerance", "0",
                    "--groups", "5", "--check-every", "50", "--seeds", "2", "--jobs", "2", "--extra", "--weights noise",
                    "--lumos", str(BIN), "--out", str(out)], check=True, capture_output=True, text=True, timeout=600)
    d = json.loads(out.read_text())
    assert d["summary"]["runs"] == 2 and [r["seed"] for r in d["runs"]] == [0, 1]
    assert all(r["looks_made"] == 2 and r["target_samples_used"] == 100 * 40 for r in d["runs"]), d["runs"]
    assert "--weights noise" in d["command"]
    # a calibrate error stops the script with that error's line
    p = subprocess.run([sys.executable, str(ROOT / "sim_bridge/scripts/anytime_coverage.py"), "--task", "rotated-swimmer",
                        "--rollouts", "100", "--source-rollouts", "400", "--tolerance", "0", "--seeds", "1",
                        "--extra", "--weights noise --prune", "--lumos", str(BIN), "--out", str(tmp_path / "x.json")],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode != 0 and "--prune" in p.stderr and "Traceback" not in p.stderr, p.stderr


@pytest.mark.parametrize("flags,needle", [
    (["--confidence", "0.9"], "need --tolerance"),
    (["--tolerance=-1"], "--tolerance must be a finite number >= 0"),
    (["--tolerance", "0.1", "--confidence", "1"], "--confidence must be in (0, 1)"),
    (["--tolerance", "0.1", "--groups", "1"], "--groups must be in 2..=1000"),
    (["--tolerance", "0.1", "--rollouts", "5"], "at least --groups (20) target"),
    (["--tolerance", "0.1", "--check-every", "0"], "--check-every must be at least 1"),
    (["--tolerance", "0.1", "--checkpoint", "/tmp/x.ck"], "cannot be combined with --checkpoint"),
    (["--tolerance", "0.1", "--method", "mlp"], "--method lin only"),
])
def test_anytime_flags_out_of_range(flags, needle, tmp_path):
    res = lumos("calibrate", "--task", "rotated-swimmer", "--out", str(tmp_path / "m.json"), *flags)
    line = one_line_error(res)
    assert needle in line, line


# --- --prune: only the coefficients the calibration determines ------------------------------

def test_prune_removes_undetermined_coefficients_and_counts_every_sample(tmp_path):
    # RotatedAnt from 100 rollouts: open-loop actions barely excite some contact-force
    # directions, so least squares fills them with amplified noise (error ~10); the jackknife
    # over 10 rollout groups drops what it cannot tell from 0. The ground truth only scores.
    common = ["--task", "rotated-ant", "--rollouts", "100", "--source-rollouts", "200",
              "--horizon", "106", "--seed", "1"]
    plain = calibrate_json(*common, "--out", str(tmp_path / "plain.json"))
    r = calibrate_json(*common, "--prune", "--out", str(tmp_path / "pruned.json"))
    p = r["prune"]
    assert p["groups"] == 10 and p["delta"] == 0.01
    assert abs(p["quantile"] - 3.2498) < 1e-3  # t_9(0.995)
    assert p["coefficients"] == p["rank"] * r["d_s"] == plain["rank"] * 105
    assert 0 < p["noise_directions"] < p["rank"], p  # contact forces: below their noise
    assert 0 < p["kept"] < p["coefficients"] and p["directions_kept"] <= p["rank"]
    # the one look holds the same rollouts as the plain run (seeds do not depend on chunks)
    assert r["target_samples"] == plain["target_samples"] == 100 * 106
    assert r["source_samples"] == plain["source_samples"]
    assert abs(p["undo_error_max_unpruned"] - plain["undo_error_max"]) < 1e-6 * plain["undo_error_max"]
    assert r["undo_error_max"] < 0.5 * plain["undo_error_max"], (r["undo_error_max"], plain["undo_error_max"])
    assert r["residual"] >= p["residual_rms_unpruned"]
    assert "anytime" not in r and "prune" not in plain
    assert_balanced(r)
    saved = json.loads((tmp_path / "pruned.json").read_text())
    assert saved["metadata"]["prune"]["kept"] == p["kept"]


def test_prune_leaves_a_well_excited_design_alone(tmp_path):
    # RotatedHalfCheetah from two sequences of 90 steps: every direction excited above its
    # noise, so the map is the plain least-squares one.
    common = ["--task", "rotated-halfcheetah", "--rollouts", "100", "--source-rollouts", "500",
              "--horizon", "90", "--sequences", "2", "--seed", "2"]
    plain = calibrate_json(*common, "--out", str(tmp_path / "plain.json"))
    r = calibrate_json(*common, "--prune", "--out", str(tmp_path / "pruned.json"))
    p = r["prune"]
    assert p["noise_directions"] == 0 and p["kept"] == p["coefficients"], p
    a = json.loads((tmp_path / "plain.json").read_text())
    b = json.loads((tmp_path / "pruned.json").read_text())
    assert np.allclose(a["a"], b["a"], rtol=0, atol=1e-12) and np.allclose(a["b"], b["b"], rtol=0, atol=1e-12)
    assert r["target_samples"] == plain["target_samples"] == 2 * 100 * 90


@pytest.mark.parametrize("flags,needle", [
    (["--prune", "0"], "--prune level must be in (0, 1), got 0"),
    (["--prune", "--tolerance", "1"], "--prune cannot be combined with --tolerance"),
    (["--prune", "--checkpoint", "/tmp/x.ck"], "--prune cannot be combined with --checkpoint"),
    (["--prune", "--method", "mlp"], "--prune is for --method lin"),
    (["--prune", "--rollouts", "5"], "--prune needs at least --groups (10) target"),
    (["--groups", "5"], "--groups needs --tolerance or --prune"),
])
def test_prune_flags_out_of_range(flags, needle, tmp_path):
    res = lumos("calibrate", "--task", "rotated-swimmer", "--out", str(tmp_path / "m.json"), *flags)
    line = one_line_error(res)
    assert needle in line, line
