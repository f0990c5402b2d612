"""docs/results/design/seeds_table.py: paired ratios, crossings and the bootstrap of run_design_seeds.sh's files."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "docs" / "results" / "design" / "seeds_table.py"
sys.path.insert(0, str(SCRIPT.parent))

import seeds_table  # noqa: E402

SOURCE = [100.0, 200.0, 300.0, 400.0]


def write_run(out: Path, name: str, r: int, seed: int, lifted: list[float], samples: int, error: float = 0.1,
              horizon: int = 90):
    (out / f"{name}-r{r}-s{seed}.deploy.json").write_text(json.dumps(
        {"rows": [{"row": "lifted", "returns": lifted, "return_mean": sum(lifted) / len(lifted)}]}))
    (out / f"{name}-r{r}-s{seed}.calibrate.json").write_text(json.dumps(
        {"target_samples": samples, "undo_error_max": error, "actions": name.split("-")[0], "weights": "noise",
         "horizon": horizon, "sequences": 2, "source_samples": 2000 * 2 * horizon}))


def sweep(tmp_path: Path, design: dict, random: dict, source: dict | None = None) -> Path:
    """A results folder: {rollouts: [per-seed factor on the source returns]} per choice."""
    out = tmp_path / "sweep"
    out.mkdir()
    (out / "source.deploy.json").write_text(json.dumps({"rows": [{"row": "source", "returns": SOURCE}]}))
    for name, curve in (("design-snr-noise", design), ("random-noise", random), ("source-noise", source or {})):
        for r, factors in curve.items():
            for seed, f in enumerate(factors):
                write_run(out, name, r, seed, [f * s for s in SOURCE], samples=90 * r)
    return out


def run(out: Path, *args: str) -> str:
    return subprocess.run([sys.executable, str(SCRIPT), str(out), *args], check=True, capture_output=True,
                          text=True).stdout


def test_paired_ratio_is_the_ratio_of_means_with_the_delta_method_error():
    r, se = seeds_table.paired_ratio([90.0, 210.0, 270.0, 430.0], SOURCE)
    assert r == pytest.approx(1000.0 / 1000.0)
    d = [90 - 100, 210 - 200, 270 - 300, 430 - 400]
    m = sum(d) / 4
    sd = math.sqrt(sum((x - m) ** 2 for x in d) / 3)
    assert se == pytest.approx(sd / 2 / 250.0)
    # a map that scales every episode by the same factor has no paired error
    assert seeds_table.paired_ratio([0.5 * s for s in SOURCE], SOURCE) == pytest.approx((0.5, 0.0))


def test_crossings_and_the_bootstrap_factor(tmp_path: Path):
    # design crosses at r = 25 on every seed; random only at r = 100: 4x fewer target samples
    out = sweep(tmp_path, design={10: [0.9, 0.92, 0.91], 25: [0.96, 0.97, 0.99]},
                random={10: [0.5, 0.6, 0.7], 25: [0.8, 0.9, 0.85], 100: [0.96, 0.95, 0.99]})
    text = run(out, "--boot", "200", "--json", str(tmp_path / "s.json"))
    assert "design-snr-noise 2,250, random-noise 9,000" in text
    assert "| 2,250 | 0.973 ± 0.009 (3) | 3 of 3 |" in text
    assert "≥ 2x fewer target samples in 100%" in text and "median factor 4" in text
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["crossing"] == {"design-snr-noise": 2250, "random-noise": 9000}
    assert s["bootstrap"]["share_ge_2x"] == 1.0
    row = [b for b in s["budgets"] if b["target_samples"] == 2250][0]
    assert (row["design-snr-noise"]["horizon"], row["design-snr-noise"]["rollouts"]) == (90, 25)
    assert row["difference_random-noise"]["mean"] == pytest.approx(0.123333, abs=1e-5)
    # each map's paired standard error is kept: 0 for a map that scales every episode alike
    assert row["design-snr-noise"]["ratio_ses"] == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)


def test_the_better_paper_choice_is_the_yardstick_and_a_choice_off_the_grid_says_so(tmp_path: Path):
    # source-anchored crosses at r = 10 with the design: no saving; random never crosses
    out = sweep(tmp_path, design={10: [0.96, 0.97]}, random={10: [0.5, 0.6], 25: [0.8, 0.9]},
                source={10: [0.99, 0.95]})
    text = run(out, "--boot", "100")
    assert "random-noise >2,250" in text and "source-noise 900" in text
    assert "≥ 2x fewer target samples in 0%" in text and "median factor 1" in text


def test_a_missing_source_deploy_is_a_one_line_error(tmp_path: Path):
    out = tmp_path / "empty"
    out.mkdir()
    p = subprocess.run([sys.executable, str(SCRIPT), str(out)], capture_output=True, text=True)
    assert p.returncode != 0 and "source.deploy.json" in p.stderr and "Traceback" not in p.stderr


def test_make_results_renders_the_summary(tmp_path: Path):
    pytest.importorskip("matplotlib")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    import make_results

    out = sweep(tmp_path, design={10: [0.9, 0.92, 0.91], 25: [0.96, 0.97, 0.99]},
                random={10: [0.5, 0.6, 0.7], 100: [0.96, 0.95, 0.99]}, source={10: [0.1, 0.2, 0.3]})
    res = tmp_path / "results"
    (res / "design_seeds" / "rotated-halfcheetah").mkdir(parents=True)
    run(out, "--boot", "50", "--json", str(res / "design_seeds" / "rotated-halfcheetah" / "summary.json"))
    md = tmp_path / "RESULTS.md"
    make_results.main(["--results", str(res), "--out", str(md)])
    text = md.read_text()
    assert "### rotated-halfcheetah" in text
    assert "| 2,250 | 0.973 ± 0.009 (3 of 3) | 0.1 | not run |  | not run |  |" in text
    assert "| 900 | 0.910 ± 0.006 (0 of 3) | 0.1 | 0.600 ± 0.058 (0 of 3) | 0.1 | 0.200 ± 0.058 (0 of 3) | 0.1 | +0.310 ± 0.055 | +0.710 ± 0.055 |" in text
    assert "design-snr-noise 2,250, random-noise 9,000, source-noise not on the grid" in text
    assert "in 100% of them" in text and (res / "plots" / "design_seeds.png").stat().st_size > 1000


def test_maps_of_one_choice_calibrated_two_ways_are_refused(tmp_path: Path):
    out = sweep(tmp_path, design={10: [0.9, 0.95]}, random={10: [0.5, 0.6]})
    c = out / "random-noise-r10-s1.calibrate.json"
    c.write_text(json.dumps({**json.loads(c.read_text()), "weights": "uniform"}))
    p = subprocess.run([sys.executable, str(SCRIPT), str(out)], capture_output=True, text=True)
    assert p.returncode != 0 and "random-noise maps were calibrated in 2 ways" in p.stderr


def test_a_deploy_without_its_report_or_a_bad_file_is_a_one_line_error(tmp_path: Path):
    out = sweep(tmp_path, design={10: [0.9]}, random={10: [0.5]})
    (out / "random-noise-r10-s0.calibrate.json").unlink()
    p = subprocess.run([sys.executable, str(SCRIPT), str(out)], capture_output=True, text=True)
    assert p.returncode != 0 and "random-noise-r10-s0.calibrate.json" in p.stderr and "Traceback" not in p.stderr
    (out / "random-noise-r10-s0.calibrate.json").write_text("{}")
    p = subprocess.run([sys.executable, str(SCRIPT), str(out)], capture_output=True, text=True)
    assert p.returncode != 0 and "missing target_samples" in p.stderr and "Traceback" not in p.stderr
    (out / "design-snr-noise-r10-s0.deploy.json").write_text('{"rows": []}')
    p = subprocess.run([sys.executable, str(SCRIPT), str(out)], capture_output=True, text=True)
    assert p.returncode != 0 and "no 'lifted' row" in p.stderr and "Traceback" not in p.stderr


def test_a_horizon_suffix_is_another_budget_of_the_same_choice(tmp_path: Path):
    # RotatedAnt's way below one full-horizon rollout pair: the same two choices at H = 45 (suffix -h45)
    out = sweep(tmp_path, design={10: [0.97, 0.99]}, random={10: [0.96, 0.98]})
    for name, f in (("design-snr-noise-h45", 0.96), ("random-noise-h45", 0.5)):
        for seed in (0, 1):
            write_run(out, name, 10, seed, [f * s for s in SOURCE], samples=45 * 10, horizon=45)
    text = run(out, "--boot", "100", "--json", str(tmp_path / "s.json"))
    assert "| 450 | 0.960 ± 0.000 (2) |" in text and "| 900 | 0.980 ± 0.010 (2) |" in text
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["crossing"] == {"design-snr-noise": 450, "random-noise": 900}
    assert "--horizon 45|90" in s["protocol"]["design-snr-noise"]
    assert [b["random-noise"]["horizon"] for b in s["budgets"]] == [45, 90]
    # a second map of one choice and seed at the same target samples (H = 45 x 20 = H = 90 x 10) is refused
    write_run(out, "random-noise-h45", 20, 0, SOURCE, samples=900, horizon=45)
    p = subprocess.run([sys.executable, str(SCRIPT), str(out)], capture_output=True, text=True)
    assert p.returncode != 0 and "two random-noise maps of seed 0 at 900 target samples" in p.stderr
    assert "Traceback" not in p.stderr
