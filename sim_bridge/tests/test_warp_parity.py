"""Parity of the warp backend (mujoco-warp on warp's CPU device) with the CPU backend.

The warp backend draws initial states with its own counter-based generator (one device
kernel for all worlds, see test_warp_reset.py); here it is built with reset_draw="pcg64",
which draws them with the CPU backend's own host code, so both backends start from the
same states (checked bitwise, and on the device equal to their float32 rounding), auto-resets
included. Same actions -> the same observations within a float32 tolerance:

* Swimmer (no contacts), 20 env steps: atol 2e-5 + rtol 1e-5. mujoco-warp computes in
  float32 (eps 6e-8); measured max |warp - cpu| 4.4e-6 on observations of magnitude <= 4.4
  over 10 steps (~1e-6 relative, a few dozen ulps accumulated over 4 substeps per env step),
  stable over the horizon; the bound leaves ~5x margin. A wrong substep count, action row,
  observation index or reset draw is >= 1e-3.
* HalfCheetah (floor contacts, chaotic), 3 env steps: atol 5e-4. Measured 9.2e-6 / 7.0e-5 /
  8.9e-5 after steps 1 / 2 / 3 (observations up to ~14). The dynamics amplify any rounding
  quickly: two CPU (float64) runs whose initial states differ by 1e-6 differ by 2.3e-4 after
  one step and O(1) after 25, so only a short horizon has a float32-level tolerance.
* Not tested here (documented in docs/WARP.md): after the first frictional contact the
  trajectories of contact-rich models separate at O(0.1) per contact event, because
  mujoco-warp orients a capsule-plane contact's tangent frame differently from MuJoCo C
  and the pyramidal friction cone depends on that orientation (Ant, measured: same contact,
  same dist/margin/D, different pyramid-edge aref and forces).

The first call per model compiles warp's kernels (~45-60 s on 2 cores, cached in
~/.cache/warp); the whole file then runs in about 1-2 minutes.
"""

from __future__ import annotations

import numpy as np
import pytest

wp = pytest.importorskip("warp", reason="warp-lang is not installed (pip install -r requirements.txt)")
pytest.importorskip("mujoco_warp", reason="mujoco-warp is not installed (pip install -r requirements.txt)")

from lumos_bridge.backend_cpu import CpuSimulator  # noqa: E402
from lumos_bridge.backend_warp import WarpOverflowError, WarpSimulator  # noqa: E402

SEEDS = [(7,), (1, 2, 3), (2026, 0, 5), (11, 4)]
CASES = {  # source: (env steps, atol, rtol)
    "swimmer": (20, 2e-5, 1e-5),
    "halfcheetah": (3, 5e-4, 0.0),
}


@pytest.fixture(scope="module", params=list(CASES))
def pair(request):
    w = WarpSimulator(request.param, device="cpu", reset_draw="pcg64")
    c = CpuSimulator(request.param, nthreads=1)
    yield request.param, w, c
    w.close()
    c.close()


def actions_for(sim, n_steps, seed=0, n=None):
    rng = np.random.default_rng(seed)
    shape = (n_steps, sim.act_dim) if n is None else (n_steps, n, sim.act_dim)
    return rng.uniform(sim.act_low, sim.act_high, shape)


def test_same_initial_states(pair):
    name, w, c = pair
    q_w, v_w = w.initial_qpos_qvel(SEEDS)
    q_c, v_c = c.initial_qpos_qvel(SEEDS)
    assert np.array_equal(q_w, q_c) and np.array_equal(v_w, v_c)
    assert np.array_equal(w.reset(SEEDS), c.reset(SEEDS))
    # on the device: the float32 rounding of the same states
    assert np.array_equal(w.d.qpos.numpy(), q_c.astype(np.float32))
    assert np.array_equal(w.d.qvel.numpy(), v_c.astype(np.float32))


def test_open_loop_matches_cpu(pair):
    name, w, c = pair
    steps, atol, rtol = CASES[name]
    acts = actions_for(c, steps)
    ow = w.open_loop(acts, SEEDS, steps + 1)
    oc = c.open_loop(acts, SEEDS, steps + 1)
    assert ow.shape == oc.shape == (steps + 1, len(SEEDS), c.obs_dim) and ow.dtype == np.float64
    assert np.array_equal(ow[0], oc[0])  # obs of s_0: host, exact
    np.testing.assert_allclose(ow, oc, atol=atol, rtol=rtol)
    # and the streaming form yields the same rows (float32)
    rows = [np.array(o, copy=True) for _, o in w.iter_open_loop(acts, SEEDS, steps + 1)]
    assert rows[1].dtype == np.float32
    np.testing.assert_array_equal(np.stack(rows[1:]).astype(np.float64), ow[1:])


def test_closed_loop_with_autoreset_matches_cpu(pair):
    name, w, c = pair
    steps, atol, rtol = CASES[name]
    k = min(steps, 3)
    w.max_episode_steps = c.max_episode_steps = 2  # truncation -> same-step auto-reset
    try:
        acts = actions_for(c, k, seed=4, n=len(SEEDS))
        np.testing.assert_array_equal(w.reset(SEEDS), c.reset(SEEDS))
        for t in range(k):
            ow, rw, tw, uw = w.step(acts[t])
            oc, rc, tc, uc = c.step(acts[t])
            assert np.array_equal(tw, tc) and np.array_equal(uw, uc)
            np.testing.assert_allclose(w.final_obs, c.final_obs, atol=atol, rtol=rtol)
            np.testing.assert_allclose(ow, oc, atol=atol, rtol=rtol)
            # reward: a finite difference of positions over dt, so rounding is / dt
            np.testing.assert_allclose(rw, rc, atol=atol / c.dt * 4, rtol=1e-4)
            if uc.any():  # auto-reset rows: the next episode's exact first observation
                assert np.array_equal(ow[uc], oc[uc])
    finally:
        w.max_episode_steps = c.max_episode_steps = 1000


def test_overflow_is_detected_not_silent():
    w = WarpSimulator("halfcheetah", device="cpu", nconmax=1, njmax=1)
    acts = actions_for(w, 20, seed=1)
    with pytest.raises(WarpOverflowError, match="NEFC|NARROWPHASE|BROADPHASE"):
        w.open_loop(acts, SEEDS, 21)
    assert w.contact_sizing == {"nconmax": 1, "njmax": 1}
