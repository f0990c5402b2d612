"""The warp backend's counter-based initial-state draw (reset_draw="counter", the default).

One device kernel draws every world's initial state from a SplitMix64 stream keyed by a
hash of the rollout's seed tuple, so a state depends on its tuple only: not on the batch
it is drawn in, its position there, or earlier calls. That is what lets a re-issued chunk
reproduce its samples exactly. Checked here on warp's CPU device against the numpy reference
`counter_draw`, plus the distribution (Gymnasium's reset noise) on the host.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("warp", reason="warp-lang is not installed (pip install -r requirements.txt)")
pytest.importorskip("mujoco_warp", reason="mujoco-warp is not installed (pip install -r requirements.txt)")

from lumos_bridge.backend_warp import WarpSimulator, counter_draw, counter_words  # noqa: E402
from lumos_bridge.sources import source_spec  # noqa: E402


def job_seeds(seed, role, job, begin, n):
    s = np.empty((n, 4), np.uint64)
    s[:, 0], s[:, 1], s[:, 2] = seed, role, job
    s[:, 3] = np.arange(begin, begin + n)
    return s


@pytest.fixture(scope="module", params=["halfcheetah", "swimmer"])  # normal / uniform qvel noise
def sim(request):
    w = WarpSimulator(request.param, device="cpu")
    yield w
    w.close()


def device_state(w, seeds):
    """(qpos, qvel) on the device after the reset of a horizon-1 open loop, and obs_0."""
    rows = [np.array(o, copy=True) for _, o in w.iter_open_loop(np.zeros((0, w.act_dim)), seeds, 1)]
    return w.d.qpos.numpy().copy(), w.d.qvel.numpy().copy(), rows[0]


def test_device_draw_equals_host_reference(sim):
    seeds = job_seeds(2026, 1, 3, 40, 9)
    q, v, obs0 = device_state(sim, seeds)
    qh, vh = sim.initial_qpos_qvel(seeds)
    # one float64 draw, rounded once to the device's float32 state
    np.testing.assert_array_equal(q, qh.astype(np.float32))
    np.testing.assert_array_equal(v, vh.astype(np.float32))
    assert obs0.dtype == np.float32
    np.testing.assert_array_equal(obs0, sim.spec.observe(q, v, None).astype(np.float32))


def test_state_depends_on_the_tuple_only(sim):
    """A chunk split differently, reordered, or given as tuples draws the same states."""
    whole = job_seeds(5, 0, 1, 100, 12)
    acts = np.random.default_rng(0).uniform(sim.act_low, sim.act_high, (2, sim.act_dim))
    ref = sim.open_loop(acts, whole, 3)
    again = sim.open_loop(acts, whole, 3)
    np.testing.assert_array_equal(again, ref)  # every call
    first, second = sim.open_loop(acts, whole[:5], 3), sim.open_loop(acts, whole[5:], 3)
    np.testing.assert_array_equal(np.concatenate([first, second], axis=1), ref)  # re-chunked
    perm = np.random.default_rng(1).permutation(12)
    np.testing.assert_array_equal(sim.open_loop(acts, whole[perm], 3), ref[:, perm])
    as_tuples = [tuple(int(x) for x in row) for row in whole]
    np.testing.assert_array_equal(sim.open_loop(acts, as_tuples, 3), ref)


def test_distinct_tuples_give_distinct_states(sim):
    seeds = [(7,), (7, 0), (0, 7), (7, 0, 0), (8,), (1, 2, 3, 4, 5, 6)]
    q, v = sim.initial_qpos_qvel(seeds)
    x = np.concatenate([q, v], axis=1)
    assert len({row.tobytes() for row in x}) == len(seeds)
    words, lens = counter_words(seeds)
    assert lens.tolist() == [1, 2, 2, 3, 1, 6]
    # tuples of mixed lengths on the device too
    qd, vd, _ = device_state(sim, seeds)
    np.testing.assert_array_equal(qd, q.astype(np.float32))
    np.testing.assert_array_equal(vd, v.astype(np.float32))


def test_closed_loop_reset_draws_the_same_states(sim):
    seeds = job_seeds(3, 0, 0, 0, 6)
    _, _, obs0 = device_state(sim, seeds)
    obs = sim.reset([tuple(int(x) for x in r) for r in seeds])  # host draw, float64
    np.testing.assert_array_equal(obs.astype(np.float32), obs0)


@pytest.mark.parametrize("source", ["halfcheetah", "swimmer", "ant"])
def test_draws_follow_gymnasium_reset_noise(source):
    spec = source_spec(source)
    n = 20000
    import mujoco

    m = mujoco.MjModel.from_xml_path(spec.xml_path)
    d = mujoco.MjData(m)
    words, lens = counter_words(job_seeds(11, 1, 0, 0, n))
    q, v = counter_draw(spec, words, lens, d.qpos.copy(), d.qvel.copy())
    s = spec.noise_scale
    dq, dv = q - d.qpos, v - d.qvel
    assert dq.min() >= -s and dq.max() < s
    se = s / np.sqrt(3) / np.sqrt(n)  # standard error of a uniform(-s, s) mean
    assert np.abs(dq.mean(axis=0)).max() < 5 * se
    np.testing.assert_allclose(dq.std(axis=0), s / np.sqrt(3), rtol=0.03)
    if spec.qvel_noise == "uniform":
        assert dv.min() >= -s and dv.max() < s
        np.testing.assert_allclose(dv.std(axis=0), s / np.sqrt(3), rtol=0.03)
    else:
        np.testing.assert_allclose(dv.std(axis=0), s, rtol=0.03)
        assert np.abs(dv.mean(axis=0)).max() < 5 * s / np.sqrt(n)
        # both Box-Muller outputs are used: neighbouring coordinates uncorrelated
        c = np.corrcoef(dv.T)
        assert np.abs(c - np.eye(c.shape[0])).max() < 0.05
    # coordinates of one world, and worlds, are uncorrelated
    c = np.corrcoef(dq.T)
    assert np.abs(c - np.eye(c.shape[0])).max() < 0.05


def test_bad_seed_arrays_are_refused():
    with pytest.raises(ValueError, match="negative"):
        counter_words(np.array([[1, -2]]))
    with pytest.raises(ValueError, match="shape"):
        counter_words(np.array([1, 2]))
    with pytest.raises(ValueError, match="seeds\\[1\\]"):
        counter_words([(1,), ()])
