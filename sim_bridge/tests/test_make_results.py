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


def render(res: Path, tmp_path: Path) -> str:
    """RESULTS.md as make_results writes it from the results folder `res`."""
    out = tmp_path / "RESULTS.md"
    make_results.main(["--results", str(res), "--out", str(out)])
    return out.read_text()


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
    text = render(res, tmp_path)
    # the sample-efficiency row: LUMOS reaches at 200 (350.5 >= 342), PPO never within 3000 steps
    assert "| rotated-swimmer | lin | 360 | 342 | 200 | 1 | >3,000 |" in text
    assert ">15x" in text and "| 20 | 1 | 123.4 |" in text
    # matched budgets: PPO's first evaluation at or after each LUMOS budget (step 0 is before 20)
    assert ("Matched budgets, PPO from scratch: 20 samples: PPO 100 at step 1,000 (LUMOS 123.4); "
            "200 samples: PPO 100 at step 1,000 (LUMOS 350.5).") in text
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
    text = render(res, tmp_path)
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
    assert ("sample_efficiency.py run --task rotated-swimmer --actions design --design-criterion snr "
            "--design-budget 512 --rollouts 2 5 --out docs/results/sample_efficiency") in render(res, tmp_path)


def _polar_run(stem: Path, seed: int, source_rollouts: int, lifted: list[list[float]]) -> None:
    """A PolarHalfCheetah MLP report and one deploy file per deploy seed (10 episodes of `lifted[d]`)."""
    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_name(stem.name + ".report.json").write_text(json.dumps({
        "seed": seed, "source_rollouts": source_rollouts, "target_samples": 85000, "source_samples": 8500 * source_rollouts,
        "branch_inputs": {"inputs": [11, 12]}, "branch_outputs": {"outputs": None}, "verification": {"relative_rms": 0.02},
        "holdout_loss": 40.0, "fast_loss": True, "device": "cuda(0)"}))
    for d, returns in enumerate(lifted):
        src = [1000.0] * len(returns)
        stem.with_name(f"{stem.name}.deploy_ds{d}.json").write_text(json.dumps({
            "ratio_lifted_over_source": sum(returns) / sum(src),
            "rows": [{"row": "source", "return_mean": 1000.0, "returns": src},
                     {"row": "lifted", "return_mean": sum(returns) / len(returns), "returns": returns}]}))


def test_the_seed_spread_pairs_the_two_source_rollout_arms_seed_by_seed(tmp_path: Path):
    res = tmp_path / "results"
    g = res / "mlp" / "gpu_s21"
    # arm 10: seeds 4 and 5 at 0.9 and 0.8; arm 100: 0.95 and 0.9, so +0.075 on average; one fall (< 500) in arm 10
    _polar_run(g / "polar-halfcheetah_m1fl_s4", 4, 10, [[900.0] * 10] * 3)
    _polar_run(g / "polar-halfcheetah_m1fl_s5", 5, 10, [[800.0] * 10] * 2 + [[850.0] * 9 + [350.0]])
    _polar_run(g / "polar-halfcheetah_m1fl_src100_s4", 4, 100, [[950.0] * 10] * 10)
    _polar_run(g / "polar-halfcheetah_m1fl_src100_s5", 5, 100, [[900.0] * 10] * 3)
    text = render(res, tmp_path)
    assert "## 10. PolarHalfCheetah over many calibration seeds" in text
    assert "| GPU, fast loss, CUDA | 10 | 5 | 85,000 | 85,000 | [11, 12] / all | 0.02 | 40 | 0.8 / 0.8 / 0.8 | 0.8 | 1 / 30 | - | - |" in text
    # only the map with ten deploy seeds gets the 100-episode column
    assert "| 0.95 | 0 / 30 | 0.95 | 0 / 100 |" in text
    assert "GPU, 10 source rollouts: mean 0.85 over 2 seeds, lowest 0.8, highest 0.9, 1 of 2 at or above 0.9" in text
    assert "GPU, 100 minus 10 source rollouts on the same 2 seeds: +0.075 (standard error 0.025)" in text
    assert (res / "plots" / "polar_halfcheetah_seed_spread.png").stat().st_size > 1000


def _polar_ant_arm(d: Path, tag: str, seed: int, actions: str, sequences: int, ratio: float, start: str | None = None,
                   from_file: bool = False) -> None:
    """A PolarAnt LUMOS report (N sequences x 1 rollout x H 105) and three deploys at `ratio`."""
    d.mkdir(parents=True, exist_ok=True)
    design = {"start": start} if start else None
    r = {"seed": seed, "actions": "file" if from_file else actions, "target_samples": sequences * 105,
         "sequences": sequences, "rollouts": 1, "horizon": 105, "verification": {"relative_rms": 0.3}}
    if from_file:
        r["actions_file"] = {"plan": actions, "design": design}
    elif design:
        r["design"] = design
    (d / f"polar-ant_{tag}_s{seed}.report.json").write_text(json.dumps(r))
    for k in range(3):
        (d / f"polar-ant_{tag}_s{seed}.deploy_ds{k}.json").write_text(json.dumps({
            "ratio_lifted_over_source": ratio,
            "rows": [{"row": "source", "return_mean": 1000.0, "returns": [1000.0] * 10},
                     {"row": "lifted", "return_mean": 1000.0 * ratio, "returns": [1000.0 * ratio] * 10}]}))


def test_the_polar_ant_comparison_reads_each_choice_and_its_first_budget_at_the_bar(tmp_path: Path):
    res = tmp_path / "results"
    d = res / "design_polar_ant"
    # source: 0.8 / 0.9 at 1,050 (mean 0.85), 1.0 / 1.1 at 2,625; the policy-pool design 1.0 / 1.2 at 1,050
    for seed, (lo, hi) in enumerate([(0.8, 1.0), (0.9, 1.1)]):
        _polar_ant_arm(d, "q10_source", seed, "source", 10, lo)
        _polar_ant_arm(d, "q25_source", seed, "source", 25, hi)
    _polar_ant_arm(d, "q10_sdesign", 0, "design", 10, 1.0, start="source")
    _polar_ant_arm(d, "q10_sdesign", 1, "design", 10, 1.2, start="source", from_file=True)  # a saved design spent again
    _polar_ant_arm(d, "q10_design", 0, "design", 10, 0.7, start="random")
    text = render(res, tmp_path)
    assert "## 12. PolarAnt" in text
    assert "| 1,050 | 10 x 1 x 105 |  |  | 0.7 (seed 0) | 0.3 | 0.8 / 0.9 (seeds 0, 1), mean **0.850 ± 0.050** | 0.3 | 1 / 1.2 (seeds 0, 1), mean **1.100 ± 0.100** | 0.3 |" in text
    assert "source 2,625, design from the policy's sequences 1,050." in text
    assert "At 1,050 target samples, the design from the policy's sequences minus source-anchored, paired over calibration seeds 0, 1: +0.250 ± 0.050." in text
