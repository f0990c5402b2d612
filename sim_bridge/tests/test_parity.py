"""Parity of the CPU backend with Gymnasium v5 for every source task.

The backend and a `gymnasium.make(gym_id)` env are started from the same seed tuple (the
env's np_random replaced by lumos_bridge.sources.seed_rng(seed), then env.reset()) and driven
with the same random actions. Both run the same MuJoCo C code on the same states, so the
results are in fact bitwise equal; the comparisons allow rtol 1e-9 / atol 1e-12 only so
that a harmless change in the order of a float reduction (numpy's batched vs. per-env sum
of the control and contact costs) would not fail the test, while any real difference
(a wrong substep, warmstart, reset draw or observation index) is orders of magnitude larger.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from lumos_bridge.backend_cpu import CpuSimulator
from lumos_bridge.sources import SOURCES, autoreset_seed, seed_rng

RTOL, ATOL = 1e-9, 1e-12
SEEDS = [(7,), (1, 2, 3), (2026, 0, 5)]
STEPS = 50


def gym_env(spec, seed):
    env = gym.make(spec.gym_id)
    env.unwrapped.np_random = seed_rng(seed)
    obs, _ = env.reset()
    return env, obs


def view(spec, obs):
    obs = np.asarray(obs)
    return obs[..., list(spec.observed_indices)] if spec.observed_indices else obs


def actions_for(sim, n_steps, seed=0, n=None):
    rng = np.random.default_rng(seed)
    shape = (n_steps, sim.act_dim) if n is None else (n_steps, n, sim.act_dim)
    return rng.uniform(sim.act_low, sim.act_high, shape)


@pytest.fixture(scope="module", params=list(SOURCES))
def sim(request):
    s = CpuSimulator(request.param, nthreads=2)
    yield s
    s.close()


def test_seeded_reset_equals_gymnasium(sim):
    obs = sim.reset(SEEDS)
    for i, seed in enumerate(SEEDS):
        env, ref = gym_env(sim.spec, seed)
        assert np.array_equal(obs[i], view(sim.spec, ref))
        env.close()
    # open_loop's s_0 is the same state
    ol = sim.open_loop(np.zeros((0, sim.act_dim)), SEEDS, 1)
    assert np.array_equal(ol[0], obs)


def test_open_loop_equals_gymnasium(sim):
    acts = actions_for(sim, STEPS)
    obs = sim.open_loop(acts, SEEDS, STEPS + 1)
    assert obs.shape == (STEPS + 1, len(SEEDS), sim.obs_dim) and obs.dtype == np.float64
    for i, seed in enumerate(SEEDS):
        env, o = gym_env(sim.spec, seed)
        ref = [o]
        for a in acts:  # termination ignored: Gymnasium's MuJoCo envs keep stepping
            ref.append(env.step(a)[0])
        env.close()
        np.testing.assert_allclose(obs[:, i], view(sim.spec, np.array(ref)), rtol=RTOL, atol=ATOL)
    if sim.spec.name == "ant":  # the contact forces must really be exercised
        assert np.count_nonzero(obs[:, :, 27:]) > 100


def test_open_loop_uses_only_the_first_horizon_minus_1_actions(sim):
    acts = actions_for(sim, 12, seed=3)
    a = sim.open_loop(acts, SEEDS[:2], 6)
    b = sim.open_loop(acts[:5], SEEDS[:2], 6)
    assert np.array_equal(a, b)
    with pytest.raises(ValueError):
        sim.open_loop(acts[:3], SEEDS[:2], 6)


def test_closed_loop_step_equals_gymnasium(sim):
    """Rewards, termination, observations and same-step auto-reset, world by world."""
    spec = sim.spec
    acts = actions_for(sim, STEPS, seed=1, n=len(SEEDS))
    obs = sim.reset(SEEDS)
    envs = [gym_env(spec, s)[0] for s in SEEDS]
    episodes = [0] * len(SEEDS)
    n_done = 0
    for t in range(STEPS):
        obs, rew, term, trunc = sim.step(acts[t])
        for i, env in enumerate(envs):
            o, r, te, tr, _ = env.step(acts[t, i])
            np.testing.assert_allclose(sim.final_obs[i], view(spec, o), rtol=RTOL, atol=ATOL)
            np.testing.assert_allclose(rew[i], r, rtol=RTOL, atol=ATOL)
            assert bool(term[i]) == te and bool(trunc[i]) == tr
            if te or tr:
                n_done += 1
                episodes[i] += 1
                env.unwrapped.np_random = seed_rng(autoreset_seed(SEEDS[i], episodes[i]))
                o, _ = env.reset()
            np.testing.assert_allclose(obs[i], view(spec, o), rtol=RTOL, atol=ATOL)
    for env in envs:
        env.close()
    if spec.name in ("walker2d", "invertedpendulum", "invertedpendulum-masked"):
        assert n_done > 0  # random actions end these episodes: auto-reset is exercised


def test_truncation():
    sim = CpuSimulator("invertedpendulum", nthreads=1, max_episode_steps=3)
    sim.reset([(1,)])
    flags = [sim.step(np.zeros((1, 1)))[3][0] for _ in range(7)]
    assert flags == [False, False, True, False, False, True, False]
    sim.close()
