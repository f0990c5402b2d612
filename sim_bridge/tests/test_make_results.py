"""make_results.py: tables and plots come from the result files, missing ones are said so."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

pytest.importorskip("matplotlib")
SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
sys.path.insert(0, str(SCRIPTS))

import make_results  # noqa: E402
import sample_efficiency as se  # noqa: E402


def test_results_from_a_synthetic_results_dir(tmp_path: Path):
    res = tmp_path / "results"
    task_dir = res / "sample_efficiency" / "rotated-swimmer"
    task_dir.mkdir(parents=True)
    for samples, lifted in ((20, 123.4), (200, 350.5)):
        (task_dir / f"{samples}-s0.json").write_text(json.dumps({
            "task": "rotated-swimmer", "method": "lin", "seed": 0, "target_samples": samples,
            "source_returns": [360.0, 360.0], "lifted_return": lifted, "lifted_returns": [lifted, lifted],
            "ratio": lifted / 360.0, "calibrate": {"undo_error_max": 0.5},
            "commands": {"calibrate": "lumos calibrate --x", "deploy": "lumos deploy --y"},
            "machine": {"cpu": "TestCPU", "cores": 2, "load_avg_1m": 1.0}}))
    scratch = res / "sample_efficiency" / "scratch" / "rotated-swimmer-s0"
    scratch.mkdir(parents=True)
    (scratch / "curve.json").write_text(json.dumps({
        "seed": 0, "eval_every": 1000, "status": "capped", "steps": 3000,
        "points": [{"steps": k * 1000, "return_mean": r} for k, r in enumerate([0.0, 100.0, 200.0, 250.0])]}))
    se.main(["summarize", "--lumos", str(res / "sample_efficiency"), "--scratch", str(res / "sample_efficiency" / "scratch"),
             "--out", str(res / "sample_efficiency" / "summary.json")])
    out = tmp_path / "RESULTS.md"
    make_results.main(["--results", str(res), "--out", str(out)])
    text = out.read_text()
    # the sample-efficiency row: LUMOS reaches at 200 (350.5 >= 342), PPO never within 3000 steps
    assert "| rotated-swimmer | lin | 360 | 342 | 200 | 1 | >3,000 |" in text
    assert ">15x" in text and "| 20 | 1 | 123.4 |" in text
    assert (res / "plots" / "sample_efficiency_rotated-swimmer.png").stat().st_size > 1000
    # sections without files say so and give the command
    assert text.count("*Not measured yet*") >= 4 and "lumos bench ingest" in text


def test_a_twin_sweep_gets_its_own_row_and_shares_the_plot(tmp_path: Path):
    res = tmp_path / "results"
    for sub, lifted, ridge in (("sample_efficiency", 300.0, "0"), ("sample_efficiency_twin", 355.0, "twin")):
        d = res / sub / "rotated-swimmer"
        d.mkdir(parents=True)
        (d / "200-s0.json").write_text(json.dumps({
            "task": "rotated-swimmer", "method": "lin", "seed": 0, "target_samples": 200, "ridge_flag": ridge,
            "source_returns": [360.0], "lifted_return": lifted, "lifted_returns": [lifted],
            "ratio": lifted / 360.0, "calibrate": {"undo_error_max": 0.1},
            "commands": {"calibrate": f"lumos calibrate --ridge {ridge}", "deploy": "lumos deploy --y"},
            "machine": {"cpu": "TestCPU", "cores": 2, "load_avg_1m": 1.0}}))
        se.main(["summarize", "--lumos", str(res / sub), "--out", str(res / sub / "summary.json")])
    out = tmp_path / "RESULTS.md"
    make_results.main(["--results", str(res), "--out", str(out)])
    text = out.read_text()
    # plain least squares misses the bar (300 < 342), the twin reaches it at 200
    assert "| rotated-swimmer | lin | 360 | 342 | >200 |" in text
    assert "| rotated-swimmer | lin, ridge twin | 360 | 342 | 200 |" in text
    assert "sample_efficiency.py run --task rotated-swimmer --ridge twin --out docs/results/sample_efficiency_twin" in text
    assert text.count("### rotated-swimmer") == 1


def test_a_sweeps_command_names_its_budgets_and_actions_when_they_are_not_the_presets(tmp_path: Path):
    # rotated-swimmer's preset sweeps rollouts [1, 2, 5, 10, 50, 250]; this one ran 2 and 5
    # with designed sequences, so the printed command must say so to reproduce it.
    res = tmp_path / "results"
    d = res / "sample_efficiency" / "rotated-swimmer"
    d.mkdir(parents=True)
    for r in (2, 5):
        (d / f"{r * 20}-s0.json").write_text(json.dumps({
            "task": "rotated-swimmer", "method": "lin", "seed": 0, "target_samples": r * 20, "rollouts": r,
            "actions": "design", "design": {"criterion": "snr", "budget_rollouts": 512},
            "source_returns": [360.0], "lifted_return": 350.0, "lifted_returns": [350.0],
            "ratio": 350.0 / 360.0, "calibrate": {"undo_error_max": 0.1},
            "commands": {"calibrate": "lumos calibrate --x", "deploy": "lumos deploy --y"},
            "machine": {"cpu": "TestCPU", "cores": 2, "load_avg_1m": 1.0}}))
    se.main(["summarize", "--lumos", str(res / "sample_efficiency"), "--out", str(res / "sample_efficiency" / "summary.json")])
    out = tmp_path / "RESULTS.md"
    make_results.main(["--results", str(res), "--out", str(out)])
    assert ("sample_efficiency.py run --task rotated-swimmer --actions design --design-criterion snr "
            "--design-budget 512 --rollouts 2 5 --out docs/results/sample_efficiency") in out.read_text()
