"""Smoke test of sim_bridge/scripts/pendulum_noise_tolerance.py on a tiny budget: zero error
is the clean policy, a large bias runs the cart off its rail, bad flags are refused."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("mujoco")

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "sim_bridge" / "scripts"))

import pendulum_noise_tolerance as tol  # noqa: E402


def test_zero_error_is_clean_and_a_large_bias_ends_at_the_rail(tmp_path: Path):
    out = tmp_path / "r.json"
    rep = tol.main(["--sigmas", "0,0.02", "--kinds", "bias", "--episodes", "2", "--max-steps", "300", "--out", str(out)])
    assert json.loads(out.read_text())["rows"] == rep["rows"]
    clean, biased = rep["rows"]
    assert clean["angle_error"] == 0 and clean["ends"]["time"] == 2 and clean["return_mean"] == 300
    # A 0.02 rad offset: the policy balances a leaning pole, the cart accelerates at about
    # g * 0.02 and reaches the rail's end within 300 steps (12 s).
    assert biased["ends"]["rail"] == 2 and biased["return_mean"] < 300
    assert biased["angvel_error"] == pytest.approx(0.2)


@pytest.mark.parametrize("flags", [["--sigmas", "x"], ["--sigmas", "-1"], ["--kinds", "drift"], ["--episodes", "0"]])
def test_bad_flags_are_refused(flags):
    with pytest.raises(SystemExit):
        tol.main(flags)
