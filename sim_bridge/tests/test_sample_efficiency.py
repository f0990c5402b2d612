"""sample_efficiency.py: samples-to-95 % logic on hand-made records, and one real budget."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
sys.path.insert(0, str(SCRIPTS))

import sample_efficiency as se  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def rec(samples: int, seed: int, lifted: float, source: float = 100.0) -> dict:
    return {"task": "t", "method": "lin", "seed": seed, "target_samples": samples,
            "source_returns": [source, source], "lifted_return": lifted, "ratio": lifted / source}


def curve(seed: int, returns: list[float], every: int = 1000, status: str = "done") -> dict:
    # seed-dependent step offsets (n_envs rounding): evaluation k lands at or just after k*every
    pts = [{"steps": k * every + (4 * seed if k else 0), "return_mean": r} for k, r in enumerate(returns)]
    return {"seed": seed, "eval_every": every, "points": pts, "steps": pts[-1]["steps"], "status": status}


def test_both_reach_gives_the_ratio_of_first_crossings_of_the_seed_means():
    recs = [rec(10, 0, 20), rec(10, 1, 99), rec(50, 0, 96), rec(50, 1, 94), rec(200, 0, 100), rec(200, 1, 100)]
    # seed means: 10 -> 59.5, 50 -> 95.0 (= threshold 95), 200 -> 100
    curves = [curve(0, [0, 50, 96, 99]), curve(1, [0, 40, 80, 97])]
    # scratch seed means: 0, 45, 88, 98 -> first >= 95 at index 3 (steps 3004)
    res = se.summarize_task("t", recs, curves)
    assert res["threshold"] == pytest.approx(95.0)
    assert res["lumos"]["reached"] and res["lumos"]["samples_to_95"] == 50
    assert not res["lumos"]["all_seeds_at_that_budget"]  # seed 1 had 94
    assert res["scratch"]["reached"] and res["scratch"]["steps_to_95"] == 3004
    assert res["ratio"] == pytest.approx(3004 / 50) and not res["ratio_is_lower_bound"]


def test_scratch_never_reaching_is_a_lower_bound_over_the_steps_all_seeds_ran():
    recs = [rec(10, 0, 99), rec(10, 1, 98)]
    # seed 1 was cut off earlier: only indices both seeds reached count
    curves = [curve(0, [0, 50, 90, 99]), curve(1, [0, 40, 80], status="capped")]
    res = se.summarize_task("t", recs, curves)
    assert not res["scratch"]["reached"] and res["scratch"]["steps_to_95"] == 2004
    assert res["ratio"] == pytest.approx(2004 / 10) and res["ratio_is_lower_bound"]
    assert res["text"] == "LUMOS 10, scratch PPO >2,004, ratio >200x"


def test_lumos_never_reaching_has_no_ratio():
    recs = [rec(10, 0, 30), rec(100, 0, 60)]
    res = se.summarize_task("t", recs, [curve(0, [0, 99])])
    assert not res["lumos"]["reached"] and res["lumos"]["samples_to_95"] == 100
    assert res["ratio"] is None and res["text"].startswith("LUMOS >100,")


def test_mlp_task_needs_the_flag(tmp_path: Path):
    with pytest.raises(SystemExit, match="pass --mlp"):
        se.main(["run", "--task", "polar-halfcheetah", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="no budget preset"):
        se.main(["run", "--task", "nope", "--out", str(tmp_path)])


LUMOS = Path(os.environ.get("LUMOS_BIN", REPO / "target" / "release" / "lumos"))


@pytest.mark.skipif(not LUMOS.is_file(), reason="needs the lumos binary")
def test_mlp_args_reach_calibrate(tmp_path: Path):
    """--mlp-args is passed to `lumos calibrate` as is: a flag it does not know fails the
    run with calibrate's own error, before any sample is drawn."""
    with pytest.raises(SystemExit, match=r"(?s)calibrate polar-halfcheetah 8500 samples seed 0 failed.*--ensemble 2 --no-such-flag"):
        se.main(["run", "--task", "polar-halfcheetah", "--mlp", "--rollouts", "1", "--seeds", "0",
                 "--mlp-args", "--ensemble 2 --no-such-flag", "--out", str(tmp_path)])
    assert not list(tmp_path.rglob("*.json"))


@pytest.mark.skipif(not LUMOS.is_file(), reason="lumos binary not built")
def test_one_real_budget_writes_a_record_and_skips_it_next_time(tmp_path: Path, capsys):
    argv = ["run", "--task", "rotated-swimmer", "--out", str(tmp_path), "--seeds", "0",
            "--rollouts", "2", "--episodes", "2", "--maps", str(tmp_path / "maps")]
    se.main(argv)
    path = tmp_path / "rotated-swimmer" / "40-s0.json"
    r = json.loads(path.read_text())
    assert r["target_samples"] == 40 and r["rollouts"] == 2 and r["horizon"] == 20
    assert len(r["source_returns"]) == 2 and len(r["lifted_returns"]) == 2
    assert r["ratio"] == pytest.approx(r["lifted_return"] / r["source_return"], rel=1e-6)
    a, b = r["source_returns"], r["lifted_returns"]
    resid = [y - r["ratio"] * x for x, y in zip(a, b)]
    assert r["ratio_se"] == pytest.approx((sum(e * e for e in resid) / 2) ** 0.5 / r["source_return"], rel=1e-6, abs=1e-9)
    assert "--rollouts 2" in r["commands"]["calibrate"] and "$MAPS" in r["commands"]["deploy"]
    se.main(argv)
    assert "exists, skipped" in capsys.readouterr().out


def test_bad_ridge_is_refused_before_any_sample(tmp_path: Path):
    with pytest.raises(SystemExit, match="--ridge must be a number >= 0 or 'twin', got '-1'"):
        se.main(["run", "--task", "rotated-swimmer", "--out", str(tmp_path), "--ridge", "-1"])
    with pytest.raises(SystemExit, match="--ridge is a LUMOS-LIN setting"):
        se.main(["run", "--task", "polar-halfcheetah", "--mlp", "--out", str(tmp_path), "--ridge", "twin"])
    assert not (tmp_path / "rotated-swimmer").exists()


@pytest.mark.skipif(not LUMOS.is_file(), reason="lumos binary not built")
def test_ridge_reaches_calibrate_and_is_recorded(tmp_path: Path):
    se.main(["run", "--task", "rotated-swimmer", "--out", str(tmp_path), "--seeds", "0",
             "--rollouts", "2", "--episodes", "2", "--ridge", "0.25", "--maps", str(tmp_path / "maps")])
    r = json.loads((tmp_path / "rotated-swimmer" / "40-s0.json").read_text())
    assert r["ridge_flag"] == "0.25" and r["ridge"] == pytest.approx(0.25)
    assert "--ridge 0.25" in r["commands"]["calibrate"]


@pytest.mark.skipif(not LUMOS.is_file(), reason="lumos binary not built")
def test_weights_reach_calibrate_and_are_recorded(tmp_path: Path):
    se.main(["run", "--task", "rotated-swimmer", "--out", str(tmp_path), "--seeds", "0",
             "--rollouts", "2", "--episodes", "2", "--weights", "noise", "--maps", str(tmp_path / "maps")])
    r = json.loads((tmp_path / "rotated-swimmer" / "40-s0.json").read_text())
    assert r["weights"] == "noise" and "--weights noise" in r["commands"]["calibrate"]
    with pytest.raises(SystemExit, match="--weights is a LUMOS-LIN setting"):
        se.main(["run", "--task", "polar-halfcheetah", "--mlp", "--out", str(tmp_path), "--weights", "noise"])


@pytest.mark.skipif(not LUMOS.is_file(), reason="lumos binary not built")
def test_design_flags_reach_calibrate_and_are_recorded(tmp_path: Path):
    se.main(["run", "--task", "rotated-swimmer", "--out", str(tmp_path), "--seeds", "0",
             "--rollouts", "2", "--episodes", "2", "--actions", "design", "--design-criterion", "snr",
             "--design-budget", "300", "--maps", str(tmp_path / "maps")])
    r = json.loads((tmp_path / "rotated-swimmer" / "40-s0.json").read_text())
    assert r["actions"] == "design" and r["design"]["criterion"] == "snr"
    assert r["design"]["target_samples"] == 0 and r["design"]["source_rollouts"] <= 300
    assert "--design-criterion snr --design-budget 300" in r["commands"]["calibrate"]
    with pytest.raises(SystemExit, match="need --actions design"):
        se.main(["run", "--task", "rotated-swimmer", "--out", str(tmp_path), "--design-criterion", "snr"])
