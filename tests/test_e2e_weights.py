"""End-to-end `lumos calibrate --weights noise`: feasible weighted least squares on the
per-step equations (runtime/stats/src/fit.rs `solve_noise_weighted`). Real binary, real
simulators, nothing mocked. The same seed gives the same samples under both weightings, so
the two maps differ only by the fit. The task's ground truth is read only through the
report's `undo_error_max` (verification).

Run with `LUMOS_BIN=target/release/lumos .venv/bin/python -m pytest tests/test_e2e_weights.py`.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from _helpers import assert_balanced, calibrate_json, lumos, one_line_error

# RotatedWalker2d: falling walkers spread fast, so its late steps are much noisier than
# its first ones (measured: ||U^ - U*||_max 1.13 -> 0.69 and 2.96 -> 0.04 on seeds 0, 1).
COMMON = ["--task", "rotated-walker2d", "--rollouts", "100", "--source-rollouts", "400", "--horizon", "90",
          "--sequences", "2", "--sims", "1"]


@pytest.fixture(scope="module")
def fits(tmp_path_factory) -> dict:
    from lumos_bridge import map_file
    d = tmp_path_factory.mktemp("weights")
    out = {}
    for seed in ("0", "1"):
        for w in ("uniform", "noise"):
            path = d / f"{w}-{seed}.json"
            r = calibrate_json(*COMMON, "--seed", seed, "--weights", w, "--out", str(path))
            out[seed, w] = (r, map_file.load(path), path)
    return out


def test_noise_weights_fit_the_same_samples_closer_to_the_truth(fits):
    for seed in ("0", "1"):
        (ru, mu, _), (rn, mn, _) = fits[seed, "uniform"], fits[seed, "noise"]
        assert (ru["weights"], rn["weights"]) == ("uniform", "noise")
        for k in ("target_samples", "target_rollouts", "source_samples", "lambda_min"):
            assert ru[k] == rn[k], k
        assert rn["target_samples"] == 2 * 100 * 90
        assert_balanced(rn)
        assert rn["undo_error_max"] < 0.75 * ru["undo_error_max"], (seed, rn["undo_error_max"], ru["undo_error_max"])
        # the map file says how it was fitted; a uniform one keeps the old layout
        assert mn["diagnostics"]["weights"] == "noise" and "weights" not in mu["diagnostics"]


def test_a_noise_weighted_map_deploys(fits):
    _, _, path = fits["1", "noise"]
    d = json.loads(lumos("deploy", "--task", "rotated-walker2d", "--undo", str(path), "--episodes", "2",
                         "--worlds", "2", "--rows", "source,lifted", "--wait", "polite", "--json").stdout)
    assert d["map_target_samples"] == 2 * 100 * 90
    assert {r["row"] for r in d["rows"]} == {"source", "lifted"}


def test_weights_in_a_config_file_are_the_flag(fits, tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"weights": "noise"}))
    out = tmp_path / "m.json"
    r = calibrate_json(*COMMON, "--seed", "1", "--config", str(cfg), "--out", str(out))
    assert r["weights"] == "noise"
    assert r["undo_error_max"] == pytest.approx(fits["1", "noise"][0]["undo_error_max"], rel=1e-9)


def test_anytime_with_noise_weights_refits_the_weighted_map_and_bounds_it(fits, tmp_path):
    # --tolerance 0 looks twice and spends the budget: the map is the plain weighted fit of
    # the same samples (rollout seeds do not depend on the chunking), now with a bound from
    # the jackknife of the weighted fit, which re-weights every leave-one-group-out fit.
    plain = fits["1", "noise"][0]
    runs = {}
    for w in ("uniform", "noise"):
        runs[w] = calibrate_json(*COMMON, "--seed", "1", "--weights", w, "--tolerance", "0", "--groups", "10",
                                 "--check-every", "50", "--out", str(tmp_path / f"{w}.json"))
    r, a = runs["noise"], runs["noise"]["anytime"]
    assert r["weights"] == "noise" and a["looks_made"] == 2 and a["stopped_early"] is False
    assert r["target_samples"] == a["target_samples_used"] == plain["target_samples"]
    assert r["undo_error_max"] == pytest.approx(plain["undo_error_max"], rel=1e-6)
    assert a["covered"] is True and a["true_error"] == r["undo_error_max"], a
    assert_balanced(r)
    # the weighted fit is the closer one, and its bound says so
    assert a["bound"] < runs["uniform"]["anytime"]["bound"], (a["bound"], runs["uniform"]["anytime"]["bound"])


@pytest.mark.parametrize("flags, needle", [
    (["--regress", "target-on-source"], "--weights noise needs --regress source-on-target"),
    (["--free-bias", "--ridge", "1"], "--weights noise cannot be combined with --free-bias"),
    (["--prune"], "--weights noise cannot be combined with --prune"),
    (["--method", "mlp"], "--weights is for --method lin"),
])
def test_unsupported_combinations_are_refused_before_sampling(flags, needle, tmp_path):
    out = tmp_path / "m.json"
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", "--rollouts", "20",
                                "--weights", "noise", *flags, "--out", str(out)))
    assert needle in line, line
    assert not out.exists()


def test_an_unknown_weighting_is_refused(tmp_path):
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", "--weights", "heavy",
                                "--out", str(tmp_path / "m.json")))
    assert "heavy" in line and "uniform" in line, line
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"weights": "heavy"}))
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", "--config", str(cfg),
                                "--out", str(tmp_path / "m.json")))
    assert "field `weights` must be \"uniform\" or \"noise\", got \"heavy\"" in line, line


def test_a_rank_deficient_fusion_design_keeps_its_coefficients_bounded(tmp_path):
    """FusionHalfCheetah's 10 sensors per coordinate make the design rank-deficient (18 of
    171); the sensors are dependent only up to the f32 rounding of the observations. A
    weighted solve over all 171 unknowns lifted that rounding above rcond (measured at this
    budget: ||A|| 1.2e8, the map useless); the fit keeps to the row space the unweighted
    design identifies (uniform: ||A|| 12)."""
    from lumos_bridge import map_file
    norms, errs = {}, {}
    for w in ("uniform", "noise"):
        out = tmp_path / f"{w}.json"
        r = calibrate_json("--task", "fusion-halfcheetah", "--rollouts", "50", "--horizon", "171", "--sequences", "2",
                           "--source-rollouts", "200", "--sims", "1", "--seed", "0", "--weights", w, "--out", str(out))
        assert r["rank"] == 18 and r["unknowns"] == 171
        norms[w] = float(np.linalg.norm(map_file.load(out)["a"]))
        errs[w] = r["undo_error_max"]
    assert norms["noise"] < 5 * norms["uniform"], norms
    assert errs["noise"] < errs["uniform"], errs
