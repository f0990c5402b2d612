"""End-to-end `lumos calibrate --free-bias`: the ridge leaves the bias out of its penalty
(runtime/stats/src/fit.rs `solve_free_bias`). Real binary, real simulators, nothing mocked.

RotatedSwimmer's target adds +45 deg to the tip angle (obs[0]), so the true undo map has
b[0] = -pi/4 and b = 0 elsewhere (models/tasks/rotated-swimmer.json, read here only to
check the result). A large ridge pulls a penalised bias towards 0; a free one stays at the
offset the data shows.

Run with `LUMOS_BIN=target/release/lumos .venv/bin/python -m pytest tests/test_e2e_free_bias.py`.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from _helpers import ROOT, assert_balanced, calibrate_json, lumos, one_line_error

COMMON = ["--task", "rotated-swimmer", "--rollouts", "200", "--source-rollouts", "400",
          "--horizon", "40", "--sequences", "2", "--seed", "3"]
RIDGE = "30"


def truth() -> tuple[np.ndarray, np.ndarray]:
    g = json.loads((ROOT / "models/tasks/rotated-swimmer.json").read_text())["ground_truth_undo"]
    a = np.zeros((g["rows"], g["cols"]))
    for i, j, v in g["entries"]:
        a[i, j] = v
    return a, np.asarray(g["bias"])


@pytest.fixture(scope="module")
def fits(tmp_path_factory) -> dict:
    """The same samples fitted three ways: plain, ridge with a penalised bias, ridge with a
    free bias (report, map) each."""
    from lumos_bridge import map_file
    d = tmp_path_factory.mktemp("free_bias")
    out = {}
    for name, flags in [("plain", []), ("penalised", ["--ridge", RIDGE]),
                        ("free", ["--ridge", RIDGE, "--free-bias"])]:
        path = d / f"{name}.json"
        out[name] = (calibrate_json(*COMMON, *flags, "--out", str(path)), map_file.load(path))
    return out


def test_free_bias_keeps_the_offset_a_penalised_bias_shrinks(fits):
    a_star, b_star = truth()
    (_, plain), (rp, pen), (rf, free) = fits["plain"], fits["penalised"], fits["free"]
    assert rf["free_bias"] is True and rp["free_bias"] is False
    assert rf["ridge"] == rp["ridge"] == float(RIDGE)
    assert free["metadata"]["free_bias"] is True
    # The same samples: only the fit differs.
    for k in ("target_samples", "target_rollouts", "source_samples", "target", "source_accounting"):
        assert rf[k] == rp[k], k
    assert_balanced(rf)
    # A large ridge pulls the penalised bias towards 0, away from the tip's -pi/4.
    err = lambda m: abs(m["b"][0] - b_star[0])
    assert err(plain) < 0.1, plain["b"]
    assert err(free) < 0.1, free["b"]
    assert err(pen) > 2 * err(free), (pen["b"][0], free["b"][0])
    # The ridge still acts on A in both.
    shrink = lambda m: np.abs(m["a"]).sum()
    assert shrink(free) < shrink(plain) and shrink(pen) < shrink(plain)


def test_free_bias_in_a_config_file_is_the_flag(fits, tmp_path):
    from lumos_bridge import map_file
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"ridge": float(RIDGE), "free_bias": True}))
    out = tmp_path / "m.json"
    r = calibrate_json(*COMMON, "--config", str(cfg), "--out", str(out))
    assert r["free_bias"] is True
    np.testing.assert_allclose(map_file.load(out)["b"], fits["free"][1]["b"], rtol=0, atol=1e-12)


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
