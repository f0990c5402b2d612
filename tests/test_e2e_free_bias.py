"""End-to-end `lumos calibrate --free-bias`: the ridge leaves the bias out of its penalty
(runtime/stats/src/fit.rs `solve_free_bias`). Real binary, real simulators, nothing mocked.

The same seed gives the same physics in `swimmer` (the source seen as its own target) and
`rotated-swimmer`, whose observations are `phi_T = R phi + o` of the same states (a rotated
velocity pair, +45 deg on the tip angle). A ridge fit with a free bias is then the same map
seen through the transformation, `A_rot R = A_id` and `b_rot + A_rot o = b_id`, up to
rounding; with the bias penalised it is not. `R` and `o` come from the task file's ground
truth, read here only to check the result.

Run with `LUMOS_BIN=target/release/lumos .venv/bin/python -m pytest tests/test_e2e_free_bias.py`.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from _helpers import ROOT, assert_balanced, calibrate_json, lumos, one_line_error

COMMON = ["--rollouts", "200", "--source-rollouts", "400", "--horizon", "40", "--sequences", "2", "--seed", "3"]
RIDGE = "30"


def transformation() -> tuple[np.ndarray, np.ndarray]:
    """`R`, `o` of rotated-swimmer's `phi_T = R phi_S + o`, from its true undo map
    `A* = R^-1`, `b* = -R^-1 o`."""
    g = json.loads((ROOT / "models/tasks/rotated-swimmer.json").read_text())["ground_truth_undo"]
    a = np.zeros((g["rows"], g["cols"]))
    for i, j, v in g["entries"]:
        a[i, j] = v
    r = np.linalg.inv(a)
    return r, -r @ np.asarray(g["bias"])


@pytest.fixture(scope="module")
def fits(tmp_path_factory) -> dict:
    """(task, bias) -> (report, map) for the same seeded samples of swimmer and
    rotated-swimmer, fitted with the same ridge and the bias free or penalised."""
    from lumos_bridge import map_file
    d = tmp_path_factory.mktemp("free_bias")
    out = {}
    for task in ("swimmer", "rotated-swimmer"):
        for bias, flags in (("free", ["--free-bias"]), ("penalised", [])):
            path = d / f"{task}-{bias}.json"
            r = calibrate_json("--task", task, *COMMON, "--ridge", RIDGE, *flags, "--out", str(path))
            out[task, bias] = (r, map_file.load(path))
    return out


def test_a_free_bias_fit_is_equivariant_under_the_targets_offset(fits):
    r, o = transformation()
    gaps = {}
    for bias in ("free", "penalised"):
        (rep_id, m_id), (rep_rot, m_rot) = fits["swimmer", bias], fits["rotated-swimmer", bias]
        assert rep_rot["free_bias"] is (bias == "free") and m_rot["metadata"]["free_bias"] is (bias == "free")
        assert rep_rot["ridge"] == float(RIDGE)
        # the same physics: the same sample counts on both tasks
        for k in ("target_samples", "target_rollouts", "source_samples"):
            assert rep_id[k] == rep_rot[k], k
        assert_balanced(rep_rot)
        a_gap = np.abs(m_rot["a"] @ r - m_id["a"]).max()
        b_gap = np.abs(m_rot["b"] + m_rot["a"] @ o - m_id["b"]).max()
        gaps[bias] = (a_gap, b_gap)
    assert max(gaps["free"]) < 1e-6, gaps
    # the penalised bias is what breaks it (measured: A off by ~0.1 at this ridge)
    assert gaps["penalised"][0] > 1e-2, gaps
    # and the ridge does act: the free-bias map is not the plain one
    assert np.abs(fits["swimmer", "free"][1]["a"] - np.eye(8)).max() > 1e-2


def test_free_bias_in_a_config_file_is_the_flag(fits, tmp_path):
    from lumos_bridge import map_file
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"ridge": float(RIDGE), "free_bias": True}))
    out = tmp_path / "m.json"
    r = calibrate_json("--task", "rotated-swimmer", *COMMON, "--config", str(cfg), "--out", str(out))
    assert r["free_bias"] is True
    np.testing.assert_allclose(map_file.load(out)["b"], fits["rotated-swimmer", "free"][1]["b"], rtol=0, atol=1e-12)


def test_free_bias_is_in_the_text_report(tmp_path):
    res = lumos("calibrate", "--task", "rotated-swimmer", "--rollouts", "20", "--ridge", "0.5",
                "--free-bias", "--out", str(tmp_path / "m.json"))
    assert res.returncode == 0, res.stderr
    assert "ridge 0.5 (bias free)" in res.stdout, res.stdout


@pytest.mark.parametrize("flags,needle", [
    (["--no-affine"], "--free-bias needs the affine fit"),
    (["--regress", "target-on-source"], "--free-bias needs --regress source-on-target"),
    (["--method", "mlp"], "--free-bias is for --method lin"),
])
def test_free_bias_refuses_fits_without_a_bias_to_free(flags, needle, tmp_path):
    out = tmp_path / "m.json"
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", "--rollouts", "20",
                                "--free-bias", *flags, "--out", str(out)))
    assert needle in line, line
    assert not out.exists()


def test_free_bias_config_field_must_be_a_bool(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"free_bias": "yes"}))
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", "--config", str(cfg),
                                "--out", str(tmp_path / "m.json")))
    assert "free_bias" in line, line
