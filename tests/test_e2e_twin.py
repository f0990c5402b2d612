"""End-to-end `lumos calibrate --ridge twin`: the ridge chosen on the source calibrated
against itself (runtime/service/src/twin.rs, runtime/stats/src/twin.rs). Real binary, real
simulators, real deployments of the shipped source policy; nothing is mocked.

The budgets are tiny (50 target rollouts, 2 twin episodes, 3 candidate ridges): these
tests check the plumbing, accounting and bookkeeping of the choice, not its quality.
Each twin run costs ~10-15 s, mostly the candidates' deployments (1000-step Swimmer
episodes, one policy process per candidate).

Run with `LUMOS_BIN=target/release/lumos .venv/bin/python -m pytest tests/test_e2e_twin.py`.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from _helpers import ROOT, assert_balanced, calibrate_json, lumos, ok_json, one_line_error

# runtime/service/src/twin.rs: mixed into the run seed for the twin's rollouts and episodes.
TWIN_SEED_SALT = 0x7477_696E_5F6C_756D

ROLLOUTS, SOURCE_ROLLOUTS, HORIZON, SEQUENCES, SEED = 50, 80, 40, 2, 1
# --source-rollouts differs from --rollouts so that the twin's rollout count (the target's)
# cannot be confused with the source's; two sequences so that the twin pairs job by job.
COMMON = ["--task", "rotated-swimmer", "--rollouts", str(ROLLOUTS), "--source-rollouts", str(SOURCE_ROLLOUTS),
          "--horizon", str(HORIZON), "--sequences", str(SEQUENCES), "--seed", str(SEED)]
# Every candidate is non-zero, so whichever is chosen the target's ridge (scale x twin
# ridge) is neither 0 nor a grid value: a fit that ignored the choice would show.
GRID = [1e-3, 1e-2, 1e-1]
TWIN = ["--ridge", "twin", "--twin-episodes", "2", "--twin-ridges", ",".join(map(str, GRID))]
TIMINGS = ("sampling_s", "deploy_s")


@pytest.fixture(scope="module")
def twin_run(tmp_path_factory) -> tuple[dict, Path]:
    """The rotated-swimmer twin run (report, map path), shared by the tests that only read it."""
    out = tmp_path_factory.mktemp("twin") / "map.json"
    return calibrate_json(*COMMON, *TWIN, "--out", str(out)), out


def assert_choice_is_consistent(t: dict, grid: list[float]) -> None:
    """The candidates, the smoothing and the choice agree with each other and with the grid:
    ratio = return / source return, smoothed = mean over grid neighbours (2 at the edges),
    chosen = first maximum of the smoothed ratio, target ridge = scale x twin ridge."""
    c = t["candidates"]
    assert [x["twin_ridge"] for x in c] == grid
    assert 0 <= t["chosen"] < len(grid) and t["twin_ridge"] == grid[t["chosen"]]
    assert t["ridge"] == pytest.approx(t["scale"] * t["twin_ridge"], rel=1e-12, abs=0)
    assert t["source_return"] > 0  # the shipped policy moves forward, so ratios are relative
    for x in c:
        assert x["ridge"] == pytest.approx(t["scale"] * x["twin_ridge"], rel=1e-12, abs=0)
        assert np.isfinite(x["return_mean"]) and x["return_std"] >= 0
        assert x["ratio"] == pytest.approx(x["return_mean"] / t["source_return"], rel=1e-12)
        # built-in source: the twin's truth (identity) is known, so its error is reported
        assert x["twin_error_max"] is not None and np.isfinite(x["twin_error_max"])
    ratios = [x["ratio"] for x in c]
    smoothed = [float(np.mean(ratios[max(i - 1, 0):i + 2])) for i in range(len(ratios))]
    assert [x["smoothed_ratio"] for x in c] == pytest.approx(smoothed, rel=1e-12)
    assert t["chosen"] == int(np.argmax(smoothed)), smoothed  # ties: the smaller ridge
    assert all(t[k] >= 0 for k in TIMINGS) and t["deploy_s"] > 0


def assert_twin_balanced(t: dict, rollouts: int, samples: int) -> None:
    """The twin's own accounting: as `assert_balanced`, and exactly its planned samples."""
    acc = t["accounting"]
    rejected = sum(acc["rejected"].values())
    assert acc["received"] == acc["accumulated"] + rejected + acc["discarded"], acc
    assert acc["sent"] == acc["accumulated"] + acc["rejected"]["nonfinite"], acc
    assert t["rollouts"] == acc["rollouts"] == rollouts, (t["rollouts"], acc)
    assert t["samples"] == acc["accumulated"] == samples, (t["samples"], acc)


def without_timings(t: dict) -> dict:
    return {k: v for k, v in t.items() if k not in TIMINGS}


# --- the choice, and that it is what the target was fitted with ---------------------------

def test_twin_picks_a_ridge_and_the_target_is_fitted_with_it(twin_run, tmp_path):
    r, out = twin_run
    t = r["twin"]
    assert t["task"] == "swimmer" and t["episodes"] == 2
    assert t["seed"] == SEED ^ TWIN_SEED_SALT
    assert_choice_is_consistent(t, GRID)
    assert r["ridge"] == t["ridge"] > 0
    assert 0.9 <= t["scale"] <= 1.1, t["scale"]  # a rotation keeps the feature energy
    # The twin runs as many rollouts as the target (not --source-rollouts), counted only
    # in `twin`: the run's own totals are those of a run without it.
    assert_twin_balanced(t, rollouts=ROLLOUTS * SEQUENCES, samples=ROLLOUTS * HORIZON * SEQUENCES)
    assert r["target_samples"] == ROLLOUTS * HORIZON * SEQUENCES
    assert r["target_rollouts"] == ROLLOUTS * SEQUENCES
    assert r["source_samples"] == SOURCE_ROLLOUTS * HORIZON * SEQUENCES
    assert_balanced(r)

    # The same flags with the chosen ridge given as a number: the same samples (seeded, and
    # untouched by the twin) and, since the fit is the same, the same map.
    fixed = tmp_path / "fixed.json"
    plain = calibrate_json(*COMMON, "--ridge", repr(t["ridge"]), "--out", str(fixed))
    assert "twin" not in plain and plain["ridge"] == t["ridge"]
    for k in ("target_samples", "target_rollouts", "source_samples", "target", "source_accounting"):
        assert plain[k] == r[k], k
    assert plain["undo_error_max"] == pytest.approx(r["undo_error_max"], rel=1e-9)

    from lumos_bridge import map_file
    m, f = map_file.load(out), map_file.load(fixed)
    assert m["format"] == "lumos-undo-map" and m["kind"] == "linear" and m["task"] == "rotated-swimmer"
    assert m["d_t"] == m["d_s"] == 8 and m["a"].shape == (8, 8) and m["b"].shape == (8,)
    assert m["target_samples"] == r["target_samples"]
    assert m["diagnostics"]["ridge"] == t["ridge"]
    assert m["metadata"]["twin"]["chosen"] == t["chosen"] and m["metadata"]["ridge"] == t["ridge"]
    np.testing.assert_allclose(m["a"], f["a"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(m["b"], f["b"], rtol=0, atol=1e-9)
    x = np.random.default_rng(0).normal(size=(5, 8))
    y = map_file.lift(m, x)
    assert y.shape == (5, 8) and np.isfinite(y).all()
    np.testing.assert_allclose(y, x @ m["a"].T + m["b"], rtol=1e-12, atol=1e-12)


def test_fusion_twin_ridge_is_scaled_by_the_sensor_energy(tmp_path):
    # FusionSwimmer sees every coordinate through 10 sensors w_j x + c_j, so the target's
    # feature energy (offsets projected out) is sum w_j^2 = 0.1267 times the twin's: the
    # twin's ridge is carried over as that fraction. The two energies come from different
    # rollouts, so the ratio is noisy: measured 0.12666 (seed 1) and 0.12606 (seed 0) at
    # this budget, within 0.5 %; 5 % still fails an unscaled ridge (scale 1) by far.
    out = tmp_path / "m.json"
    r = calibrate_json("--task", "fusion-swimmer", "--rollouts", "50", "--source-rollouts", "50",
                       "--seed", "1", *TWIN, "--out", str(out))
    t = r["twin"]
    assert r["d_t"] == 80 and r["d_s"] == 8 and r["horizon"] == 81
    assert t["task"] == "swimmer"  # the twin is the source against itself: d_T = d_S = 8
    # verification only: the sensor weights are read here, never by the runtime
    w = np.asarray(json.loads((ROOT / "models/tasks/fusion-swimmer.json").read_text())["params"]["weights"])
    expected = float((w ** 2).sum())
    assert abs(t["scale"] / expected - 1) < 0.05, (t["scale"], expected)
    assert_choice_is_consistent(t, GRID)
    assert r["ridge"] == t["ridge"] and t["ridge"] < 0.2 * t["twin_ridge"]
    assert_twin_balanced(t, rollouts=50, samples=50 * 81)
    assert r["target_samples"] == 50 * 81 and r["source_samples"] == 50 * 81
    assert_balanced(r)
    assert json.loads(out.read_text())["diagnostics"]["ridge"] == t["ridge"]


# --- determinism, and the config file ------------------------------------------------------

def test_the_same_twin_run_twice_chooses_the_same(twin_run, tmp_path):
    # The twin's rollouts and its deployments are seeded (seed ^ TWIN_SEED_SALT), so every
    # return, every candidate's error and the choice repeat exactly; only timings differ.
    first, first_out = twin_run
    again = calibrate_json(*COMMON, *TWIN, "--out", str(tmp_path / "again.json"))
    assert without_timings(again["twin"]) == without_timings(first["twin"])
    assert again["ridge"] == first["ridge"]
    assert json.loads((tmp_path / "again.json").read_text())["a"] == json.loads(first_out.read_text())["a"]


def test_ridge_twin_in_a_config_file_is_the_flag(twin_run, tmp_path):
    first, first_out = twin_run
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({
        "task": "rotated-swimmer", "rollouts": ROLLOUTS, "source_rollouts": SOURCE_ROLLOUTS,
        "horizon": HORIZON, "sequences": SEQUENCES, "seed": SEED,
        "ridge": "twin", "twin_episodes": 2, "twin_ridges": GRID,
    }))
    r = calibrate_json("--config", str(cfg), "--out", str(tmp_path / "c_map.json"))
    assert without_timings(r["twin"]) == without_timings(first["twin"])
    assert r["ridge"] == first["ridge"]
    assert json.loads((tmp_path / "c_map.json").read_text())["a"] == json.loads(first_out.read_text())["a"]


# --- bad input: one clear line, exit code 2, no map -----------------------------------------

NEED_TWIN = "--twin-episodes/--twin-ridges/--twin-draws need --ridge twin"
EXCLUSIVE = "--ridge twin cannot be combined with --tolerance or --prune"
INCREASING = "--twin-ridges must be strictly increasing"


@pytest.mark.parametrize("flags,needle", [
    (["--twin-episodes", "3"], NEED_TWIN),
    (["--twin-ridges", "0,1"], NEED_TWIN),
    (["--ridge", "0.1", "--twin-episodes", "3"], NEED_TWIN),
    (["--ridge", "twin", "--prune"], EXCLUSIVE),
    (["--ridge", "twin", "--prune", "0.05"], EXCLUSIVE),
    (["--ridge", "twin", "--tolerance", "1"], EXCLUSIVE),
    (["--ridge", "twin", "--method", "mlp"], "--ridge twin is for --method lin"),
    (["--ridge", "twin", "--regress", "target-on-source"], "--ridge twin needs --regress source-on-target"),
    (["--ridge", "abc"], '--ridge must be a number >= 0 or "twin", got "abc"'),
    (["--ridge", "Twin"], 'got "Twin"'),
    (["--ridge", "twin", "--twin-ridges", "1,0.1"], INCREASING),
    (["--ridge", "twin", "--twin-ridges", "0.1,0.1"], INCREASING),
    # `--twin-ridges -1` (with a space) is refused by clap before lumos sees it, like
    # `--ridge -1`; the `=` form reaches lumos's own check.
    (["--ridge", "twin", "--twin-ridges=-1"], "--twin-ridges must be finite numbers >= 0, got -1"),
    (["--ridge", "twin", "--twin-ridges", "0,nan"], "--twin-ridges must be finite numbers >= 0, got NaN"),
    (["--ridge", "twin", "--twin-episodes", "0"], "--twin-episodes must be in 1..=100000, got 0"),
    (["--ridge", "twin", "--twin-draws", "0"], "--twin-draws must be in 1..=64, got 0"),
    (["--twin-draws", "2"], NEED_TWIN),
])
def test_twin_flags_out_of_range(flags, needle, tmp_path):
    out = tmp_path / "m.json"
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", "--rollouts", "20",
                                "--out", str(out), *flags))
    assert needle in line, line
    assert not out.exists()


@pytest.mark.parametrize("fields,needle", [
    ({"twin_episodes": 2}, NEED_TWIN),
    ({"ridge": 0.1, "twin_ridges": [0.1]}, NEED_TWIN),
    ({"ridge": "twin", "prune": 0.01}, EXCLUSIVE),
    ({"ridge": "twin", "regress": "target-on-source"}, "--ridge twin needs --regress source-on-target"),
    ({"ridge": "twin", "twin_ridges": [1, 0.1]}, INCREASING),
    ({"ridge": "twin", "twin_ridges": []}, "--twin-ridges needs at least one ridge"),
    ({"ridge": "twin", "twin_episodes": 0}, "--twin-episodes must be in 1..=100000, got 0"),
    ({"ridge": "abc"}, 'field `ridge` must be a number >= 0 or "twin", got "abc"'),
    ({"ridge": True}, 'field `ridge` must be a number >= 0 or "twin", got true'),
])
def test_twin_config_out_of_range(fields, needle, tmp_path):
    cfg, out = tmp_path / "c.json", tmp_path / "m.json"
    cfg.write_text(json.dumps({"task": "rotated-swimmer", "rollouts": 20, **fields}))
    line = one_line_error(lumos("calibrate", "--config", str(cfg), "--out", str(out)))
    assert needle in line, line
    assert not out.exists()


def test_a_fixed_ridge_flag_refuses_the_files_twin_settings(tmp_path):
    # --ridge on the command line overrides the file's "twin", so the file's twin settings
    # would silently do nothing: refused.
    cfg, out = tmp_path / "c.json", tmp_path / "m.json"
    cfg.write_text(json.dumps({"task": "rotated-swimmer", "rollouts": 20, "ridge": "twin", "twin_episodes": 2}))
    line = one_line_error(lumos("calibrate", "--config", str(cfg), "--ridge", "0.1", "--out", str(out)))
    assert NEED_TWIN in line, line
    assert not out.exists()


def _models_without_policy(tmp_path: Path) -> dict:
    """A models dir with the task files and no trained policy (as test_e2e_calibrate's
    `_models_copy(tmp_path, None)`)."""
    models = tmp_path / "models"
    shutil.copytree(ROOT / "models/tasks", models / "tasks")
    return {"LUMOS_MODELS_DIR": str(models), "LUMOS_TASKS_DIR": str(models / "tasks")}


def test_twin_without_a_source_policy(tmp_path):
    # Checked before anything is sampled: the twin would deploy π_S, and there is none.
    out = tmp_path / "m.json"
    res = lumos("calibrate", "--task", "rotated-swimmer", "--rollouts", "4", "--ridge", "twin",
                "--out", str(out), env=_models_without_policy(tmp_path))
    line = one_line_error(res)
    assert "--ridge twin" in line and "swimmer/policy.pt" in line, line
    assert not out.exists()


def test_twin_with_a_corrupt_source_policy_fails_before_sampling(tmp_path):
    models = tmp_path / "models"
    shutil.copytree(ROOT / "models/tasks", models / "tasks")
    shutil.copytree(ROOT / "models/swimmer", models / "swimmer")
    (models / "swimmer/policy.pt").write_bytes(b"not a torchscript archive")
    env = {"LUMOS_MODELS_DIR": str(models), "LUMOS_TASKS_DIR": str(models / "tasks")}
    out = tmp_path / "m.json"
    res = lumos("calibrate", "--task", "rotated-swimmer", "--rollouts", "20", "--ridge", "twin",
                "--json", "--out", str(out), env=env)
    line = one_line_error(res)
    assert "--ridge twin" in line and "does not load" in line, line
    assert not out.exists()
    assert not (tmp_path / "m.json.twin-checkpoint").exists()


def test_a_twin_that_fails_after_sampling_keeps_the_target_samples(tmp_path):
    """The twin needs the source's task file; without it the twin fails only after the
    target was sampled. The samples stay in the automatic checkpoint, and --resume
    finishes the run from it without sampling the target again."""
    tasks = tmp_path / "tasks"
    shutil.copytree(ROOT / "models/tasks", tasks)
    (tasks / "swimmer.json").unlink()
    out = tmp_path / "m.json"
    flags = ["calibrate", "--task", "rotated-swimmer", "--rollouts", "20", "--source-rollouts", "20",
             "--ridge", "twin", "--twin-episodes", "1", "--twin-ridges", "0,0.01", "--json",
             "--out", str(out)]
    ck = tmp_path / "m.json.twin-checkpoint"
    line = one_line_error(lumos(*flags, env={"LUMOS_TASKS_DIR": str(tasks)}))
    assert "unknown task 'swimmer'" in line and f"--resume {ck}" in line, line
    assert ck.exists() and not out.exists()
    r = ok_json(lumos(*flags, "--resume", str(ck)))
    assert r["carried_over"]["target_samples"] == r["target_samples"] == 20 * 9
    assert r["twin"]["samples"] == 20 * 9 and out.exists()


def test_a_successful_twin_run_removes_its_automatic_checkpoint(tmp_path):
    out = tmp_path / "m.json"
    r = ok_json(lumos("calibrate", "--task", "rotated-swimmer", "--rollouts", "20", "--source-rollouts", "20",
                         "--ridge", "twin", "--twin-episodes", "1", "--twin-ridges", "0,0.01", "--json",
                         "--out", str(out)))
    assert out.exists() and r["checkpoint"] is None
    assert not (tmp_path / "m.json.twin-checkpoint").exists()


def test_more_twin_draws_average_independent_twins(twin_run, tmp_path):
    """--twin-draws 2: two independent twins (draw 0 is the one-draw run's own, bit for
    bit), each sampled in full and deployed, the candidates scored by the mean ratio."""
    one, _ = twin_run
    out = tmp_path / "m.json"
    r = calibrate_json(*COMMON, *TWIN, "--twin-draws", "2", "--out", str(out))
    t, t1 = r["twin"], one["twin"]
    assert t["draws"] == 2 and len(t["seeds"]) == 2 and len(t["scales"]) == 2
    assert t["seeds"][0] == t1["seed"] == t["seed"] and t["seeds"][1] != t["seeds"][0]
    assert t["scales"][0] == t1["scale"]
    assert t["scale"] == pytest.approx(np.mean(t["scales"]), rel=1e-12)
    assert_twin_balanced(t, 2 * ROLLOUTS * SEQUENCES, 2 * ROLLOUTS * HORIZON * SEQUENCES)
    assert r["target_samples"] == one["target_samples"]
    for x, x1 in zip(t["candidates"], t1["candidates"]):
        assert len(x["ratios"]) == 2 and x["ratios"][0] == x1["ratio"]
        assert x["ratio"] == pytest.approx(np.mean(x["ratios"]), rel=1e-12)
    ratios = [x["ratio"] for x in t["candidates"]]
    smoothed = [float(np.mean(ratios[max(i - 1, 0):i + 2])) for i in range(len(ratios))]
    assert t["chosen"] == int(np.argmax(smoothed))
    assert t["ridge"] == pytest.approx(t["scale"] * GRID[t["chosen"]], rel=1e-12, abs=0)
