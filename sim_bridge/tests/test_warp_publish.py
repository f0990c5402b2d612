"""The simulator process's streamed publish path for the warp backend, on warp's CPU device.

`sim.SimProcess` publishes a backend that has `iter_open_loop` step by step: each env step's
float32 rows go straight into a loaned iceoryx2 sample (a target's linear transformation
applied as a float32 matmul into the sample). Checked here:

* the float32 map equals the task's float64 Transform to float32 rounding;
* end to end through the real `lumos` binary (real simulator process, real iceoryx2, real
  Rust accumulators and fit; warp on its CPU device, tiny budget): exact sample accounting,
  the same map from two runs (determinism across processes), and the same map whatever the
  chunking (initial states depend on the rollout's seed tuple only, not on its chunk).
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("warp", reason="warp-lang is not installed (pip install -r requirements.txt)")
pytest.importorskip("mujoco_warp", reason="mujoco-warp is not installed (pip install -r requirements.txt)")

from lumos_bridge.sim import SimProcess  # noqa: E402
from lumos_bridge.tasks import make_simulator  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("LUMOS_BIN", ROOT / "target/release/lumos"))


@pytest.mark.parametrize("task", ["rotated-swimmer", "fusion-swimmer", "swimmer"])
def test_streamed_linear_map_equals_the_transform(task, monkeypatch):
    monkeypatch.setenv("LUMOS_WARP_DEVICE", "cpu")
    sim = make_simulator(task, "target", 1, backend="warp")
    base, linear = SimProcess._streaming(sim)
    assert hasattr(base, "iter_open_loop")
    seeds = np.array([[1, 1, 0, r] for r in range(6)], np.uint64)
    acts = np.random.default_rng(0).uniform(sim.act_low, sim.act_high, (3, sim.act_dim))
    want = sim.open_loop(acts, seeds, 4)  # the array path: float64 Transform of the rows
    for t, rows in base.iter_open_loop(acts, seeds, 4):
        if linear is None:
            got = np.asarray(rows, np.float32)
        else:
            got = np.empty((rows.shape[0], linear[0].shape[1]), np.float32)
            np.matmul(rows, linear[0], out=got, casting="same_kind")
            got += linear[1]
        np.testing.assert_allclose(got, want[t].astype(np.float32), rtol=1e-6, atol=1e-6)
    sim.close()


def calibrate(tmp_path: Path, name: str, *flags: str) -> tuple[dict, dict]:
    if not BIN.exists():
        pytest.fail(f"{BIN} not built (run `make build`)")
    out = tmp_path / f"{name}.json"
    res = subprocess.run(
        [str(BIN), "calibrate", "--task", "rotated-swimmer", "--backend", "warp",
         "--rollouts", "16", "--horizon", "12", "--seed", "5", "--out", str(out), "--json", *flags],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
        env=dict(os.environ, LUMOS_WARP_DEVICE="cpu"))
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout), json.loads(out.read_text())


def test_calibrate_through_the_runtime(tmp_path):
    r16, m16 = calibrate(tmp_path, "c16", "--chunk-worlds", "16")
    for role in ("target", "source_accounting"):
        a = r16[role]
        assert a["sent"] == a["received"] == a["accumulated"] == 16 * 12, (role, a)
        assert sum(a["rejected"].values()) == 0 and a["discarded"] == 0
    assert r16["target_samples"] == 16 * 12 and r16["source_samples"] == 16 * 12
    a16 = np.asarray(m16["a"], float)
    assert a16.shape == (8, 8) and np.isfinite(a16).all()
    # the same run again: the same map, bit for bit
    _, again = calibrate(tmp_path, "again", "--chunk-worlds", "16")
    assert again["a"] == m16["a"] and again["b"] == m16["b"]
    # chunks of 5 rollouts (5 + 5 + 5 + 1): every rollout keeps its initial state, so the
    # feature sums agree up to the order of the float64 summation, and the maps up to that
    # times the fit's conditioning: measured 1.3e-5 on entries up to 1.3. Initial states
    # that depended on the chunk would change the 16-rollout means, and the map, by O(0.1).
    r5, m5 = calibrate(tmp_path, "c5", "--chunk-worlds", "5")
    assert r5["target"]["accumulated"] == 16 * 12
    scale = max(np.abs(a16).max(), np.abs(m16["b"]).max(), 1.0)
    np.testing.assert_allclose(np.asarray(m5["a"], float), a16, rtol=0, atol=2e-4 * scale)
    np.testing.assert_allclose(np.asarray(m5["b"], float), np.asarray(m16["b"], float),
                               rtol=0, atol=2e-4 * scale)
