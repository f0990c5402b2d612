"""Smoke test of sim_bridge/scripts/closed_loop_map_error.py on a tiny budget: a good
linear map has a small closed-loop error, a wrong one a large error, and a map for another
task is refused."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("mujoco")

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "sim_bridge" / "scripts"))

import closed_loop_map_error  # noqa: E402

MAP = ROOT / "models/maps/matched-budget/rotated-swimmer.json"


def run(undo: Path, tmp_path: Path) -> dict:
    out = tmp_path / "r.json"
    rep = closed_loop_map_error.main(["--task", "rotated-swimmer", "--undo", str(undo), "--episodes", "1",
                                      "--max-steps", "60", "--out", str(out)])
    assert json.loads(out.read_text())["steps"] == rep["steps"] == 60
    return rep


def test_a_fitted_map_beats_a_wrong_one(tmp_path: Path):
    good = run(MAP, tmp_path)
    m = json.loads(MAP.read_text())
    m["a"] = np.eye(m["d_s"], m["d_t"]).tolist()  # the identity: ignores the 45-degree frame
    m["b"] = [0.0] * m["d_s"]
    wrong_path = tmp_path / "identity.json"
    wrong_path.write_text(json.dumps(m))
    wrong = run(wrong_path, tmp_path)
    assert len(good["rel_rms_per_component"]) == 8
    assert good["outside_box_fraction"] == 0.0  # a linear map has no box
    assert good["rel_rms_all"] < 0.5 * wrong["rel_rms_all"], (good["rel_rms_all"], wrong["rel_rms_all"])


def test_a_map_for_another_task_is_refused(tmp_path: Path):
    m = json.loads(MAP.read_text())
    m["task"] = "rotated-ant"
    p = tmp_path / "other.json"
    p.write_text(json.dumps(m))
    with pytest.raises(SystemExit, match="a map for task rotated-ant"):
        closed_loop_map_error.main(["--task", "rotated-swimmer", "--undo", str(p), "--episodes", "1"])


def test_drive_truth_measures_every_map_on_the_same_states(tmp_path: Path):
    m = json.loads(MAP.read_text())
    m["a"] = np.eye(m["d_s"], m["d_t"]).tolist()
    m["b"] = [0.0] * m["d_s"]
    wrong = tmp_path / "identity.json"
    wrong.write_text(json.dumps(m))
    args = ["--task", "rotated-swimmer", "--episodes", "1", "--max-steps", "50", "--drive", "truth"]
    good, bad = (closed_loop_map_error.main(["--undo", str(p), *args]) for p in (MAP, wrong))
    assert good["drive"] == "truth" and good["returns"] == bad["returns"]  # the same states
    assert good["rel_rms_all"] < 0.5 * bad["rel_rms_all"]
