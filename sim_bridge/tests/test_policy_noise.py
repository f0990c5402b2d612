"""Smoke test of sim_bridge/scripts/policy_noise.py on a tiny budget: no noise scores the
clean policy, a map for another task is refused."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("mujoco")

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "sim_bridge" / "scripts"))

import policy_noise  # noqa: E402

MAP = ROOT / "models/maps/matched-budget/rotated-swimmer.json"


def test_zero_noise_is_the_clean_policy_and_the_report_is_written(tmp_path: Path):
    out = tmp_path / "r.json"
    rep = policy_noise.main(["--task", "rotated-swimmer", "--undo", str(MAP), "--scale", "0", "--episodes", "2",
                             "--gait-episodes", "1", "--max-steps", "40", "--out", str(out)])
    assert json.loads(out.read_text())["returns"] == rep["returns"]
    assert rep["returns"] == rep["clean_returns"][:2] and rep["noise_std"] == [0.0] * 8
    assert rep["gait_states"] == 40 and len(rep["map_rms_error_on_gait"]) == 8


def test_noise_only_where_asked_and_other_tasks_refused(tmp_path: Path):
    rep = policy_noise.main(["--task", "rotated-swimmer", "--undo", str(MAP), "--components", "0,3", "--episodes", "1",
                             "--gait-episodes", "1", "--max-steps", "30"])
    assert [j for j, v in enumerate(rep["noise_std"]) if v > 0] == [j for j in (0, 3) if rep["map_rms_error_on_gait"][j] > 0]
    m = json.loads(MAP.read_text())
    m["task"] = "rotated-ant"
    p = tmp_path / "other.json"
    p.write_text(json.dumps(m))
    with pytest.raises(SystemExit, match="a map for task rotated-ant"):
        policy_noise.main(["--task", "rotated-swimmer", "--undo", str(p), "--episodes", "1"])
