"""Smoke tests of `lumos bench` (tiny budgets: speed is measured by the commands, not here)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(os.environ.get("LUMOS_BIN", ROOT / "target/release/lumos"))


def test_bench_fit_reports_lumos_and_the_numpy_baseline():
    res = subprocess.run([str(BIN), "bench", "fit", "--dims", "17,40", "--repeats", "1", "--json"],
                         capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stderr
    r = json.loads(res.stdout)
    assert [row["d_t"] for row in r["rows"]] == [17, 40]
    for row in r["rows"]:
        assert row["lumos_fit_ms"] > 0 and row["numpy_lstsq_ms"] > 0
        assert row["equations"] == 2 * (row["d_t"] + 1)


def test_bench_rejects_zero_repeats():
    res = subprocess.run([str(BIN), "bench", "fit", "--repeats", "0"], capture_output=True, text=True,
                         cwd=ROOT, timeout=60)
    assert res.returncode == 2 and res.stderr.startswith("lumos: error: ") and "--repeats" in res.stderr
