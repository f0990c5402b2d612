"""CPU backend: a batch of MuJoCo worlds of one source task, stepped by MuJoCo's C code.

`CpuSimulator(source, nthreads)` implements the `Simulator` API (see `sources.Simulator`)
for the role "source"; `tasks.make_simulator` wraps it with a task's transformation for the
role "target".

How it works
------------
* open_loop, every source but Ant: ONE `mujoco.rollout` call per batch of worlds over the
  whole horizon (a persistent `rollout.Rollout(nthread=nthreads)` pool, one MjData per
  thread, GIL released): nstep = (horizon-1) * frame_skip mj_steps, every env-step action
  repeated frame_skip times (exactly `env.step`'s `mj_step(model, data, nstep=frame_skip)`).
  The recorded mjSTATE_FULLPHYSICS states of every frame_skip-th substep give qpos, qvel,
  and the observation is computed from them in vectorised numpy. The initial state is the
  env's reset state (mj_resetData, then the seeded qpos/qvel); rollout starts each world
  with qacc_warmstart = 0, which is what Gymnasium has after reset (mj_resetData zeroes it
  and mj_forward does not write it), and carries the warmstart from substep to substep in
  C. So no mjSTATE_WARMSTART has to be passed and the trajectories are bitwise those of
  Gymnasium (checked by tests/test_parity.py). Worlds are split into several rollout calls
  only to bound the recorded-state buffer (`memory_budget`, 64 MiB by default).
* Ant (documented exception, a per-world loop): Gymnasium's Ant observation contains
  clip(cfrc_ext[1:]) from `mj_rnePostConstraint` called after `mj_step`. Ant integrates
  with RK4, so at that point mjData holds the contacts, constraint forces and xpos of RK4's
  LAST STAGE of the last substep, which is neither a recorded pre-step nor post-step state.
  Measured over 108 contact steps: mj_forward + mj_rnePostConstraint at the post-step state
  misses Gymnasium's cfrc_ext by up to 75 (median 1.2), at the last substep's pre-state by
  up to 348 (contacts appear and vanish within a substep). Sensors cannot help either: RK4's
  intermediate evaluations skip sensors, so a force/contact sensor added with MjSpec reads
  the first stage. Replaying the last substep from its recorded pre-state (mj_step +
  mj_rnePostConstraint) is exact with the true qacc_warmstart (which rollout does not
  return) and within 1e-12 with a zero warmstart, but costs one more substep per env step in
  a per-world Python loop anyway. So Ant's open_loop simply steps one MjData per world with
  `mujoco.mj_step(m, d, frame_skip)` + `mj_rnePostConstraint`, exactly Gymnasium's
  computation (the C calls release the GIL; worlds are spread over `nthreads` Python
  threads). Its Python cost is a few microseconds per env step against ~300 us of RK4
  physics: measured 4-5 % below raw rollout, which does not even produce cfrc_ext.
* Closed loop (`reset`/`step`): one persistent MjData per world, stepped with
  `mujoco.mj_step(m, d, frame_skip)` (threads as above). This is a deliberate deviation from
  "rollout for everything": rollout cannot return the solver warmstart, and restarting a
  rollout every env step with a zero or finite-difference warmstart drifts away from
  Gymnasium (HalfCheetah: 2e-10 after 50 steps, O(1) after 200 steps, measured), while a
  persistent MjData carries it exactly. For the small batches of a deployment loop this is
  also the lowest-latency path (no pool dispatch for n < 4).

Measured 2026-12-13 on this 2-core VM while other builds ran (load average ~3; FACTS.md
measured raw rollout at 33k env-steps/s on a quieter machine, so compare ratios, not
absolute numbers),
`python -m lumos_bridge.backend_cpu --bench` (best of 3, same call, same states recorded):

    HalfCheetah, 256 worlds, 2 threads, horizon 200 (50,944 env steps per call):
        raw mujoco.rollout                            21.5k env-steps/s
        CpuSimulator.open_loop                        21.1k env-steps/s   (+1.6 % time)
    time outside the rollout call (seeding, control tiling, obs extraction): 24 ms of
    2.43 s = 1.0 % (67 ms on the first call, which allocates the state buffer)
    Ant, 32 worlds, horizon 60, per-world path: 3.19k env-steps/s vs raw rollout 3.31k
    (+3.9 % time, 2 threads; +4.9 % with 1 thread)

Edge case: if MuJoCo flags a simulation warning (divergence), rollout freezes that world's
state for the rest of the call, whereas Gymnasium would mj_resetData it; neither result is
meaningful, but they differ.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import time
from collections.abc import Sequence

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from .sources import (MAX_EPISODE_STEPS, Simulator, SourceSpec, autoreset_seed,
                      check_seeds, load_model, seed_rng, source_spec, SeedStreams)

FULLPHYSICS = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
CTRL_SPEC = mujoco.mjtState.mjSTATE_CTRL.value


class CpuSimulator(Simulator):
    """A source task on the CPU (see the module docstring).

    Closed loop: `reset(seeds)` starts len(seeds) worlds; `step(actions)` advances all of
    them one env step and returns (obs, reward, terminated, truncated), each with a leading
    world axis. Reward and termination are Gymnasium v5's (Walker2d, Ant, InvertedPendulum
    healthy checks), truncated is elapsed_steps >= max_episode_steps (1000). Auto-reset is
    SAME-STEP (the convention of stable-baselines3's VecEnv): for a world that is done
    (terminated or truncated) the returned obs row is already the first observation of its
    next episode, its terminal observation is in `self.final_obs[i]`, and the reward and
    flags are those of the terminal step. The k-th auto-reset of world i is seeded with
    `autoreset_seed(seeds[i], k)`.

    Actions: open_loop converts them to float64; step keeps a float dtype as given (float32
    actions give Gymnasium's float32 control cost, float64 ones the float64 cost). They are
    not clipped (MuJoCo clamps ctrl to ctrlrange internally, as in Gymnasium).
    """

    def __init__(self, source: str | SourceSpec, nthreads: int = 1, *, task: str | None = None,
                 role: str = "source", max_episode_steps: int = MAX_EPISODE_STEPS,
                 memory_budget: int = 64 << 20):
        spec = source_spec(source) if isinstance(source, str) else source
        if int(nthreads) < 1:
            raise ValueError(f"nthreads must be >= 1, got {nthreads}")
        self.spec = spec
        self.source = spec.name
        self.task = task or spec.name
        self.role = role
        self.nthreads = int(nthreads)
        self.frame_skip = spec.frame_skip
        self.max_episode_steps = int(max_episode_steps)
        self.memory_budget = int(memory_budget)
        self.model, self.act_low, self.act_high, self.init_qpos, self.init_qvel = load_model(spec)
        m = self.model
        self.obs_dim = spec.obs_dim
        self.act_dim = spec.act_dim
        self.dt = m.opt.timestep * self.frame_skip  # as MujocoEnv.dt
        self._streams = SeedStreams()
        fresh = mujoco.MjData(m)
        self.nstate = mujoco.mj_stateSize(m, FULLPHYSICS)
        self._state0 = np.empty(self.nstate)
        mujoco.mj_getState(m, fresh, self._state0, FULLPHYSICS)
        self._qpos_sl = slice(1, 1 + m.nq)  # FULLPHYSICS = [time, qpos, qvel, act, ...]
        self._qvel_sl = slice(1 + m.nq, 1 + m.nq + m.nv)
        self._check_state_layout(fresh)
        self._rollout = mj_rollout.Rollout(nthread=self.nthreads if self.nthreads > 1 else 0)
        self._thread_data = [mujoco.MjData(m) for _ in range(self.nthreads)]
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._buffers: dict[str, np.ndarray] = {}
        # closed loop
        self._worlds: list[mujoco.MjData] = []
        self._seeds: list[tuple[int, ...]] | None = None
        self._episode = np.zeros(0, np.int64)
        self._elapsed = np.zeros(0, np.int64)
        self.final_obs = None

    def _check_state_layout(self, d: mujoco.MjData) -> None:
        m = self.model
        d.qpos[:] = np.arange(1, m.nq + 1)
        d.qvel[:] = -np.arange(1, m.nv + 1)
        s = np.empty(self.nstate)
        mujoco.mj_getState(m, d, s, FULLPHYSICS)
        assert np.array_equal(s[self._qpos_sl], d.qpos) and np.array_equal(s[self._qvel_sl], d.qvel)
        mujoco.mj_resetData(m, d)

    # -- initial states ---------------------------------------------------------------
    def initial_qpos_qvel(self, seeds: Sequence[tuple[int, ...]]) -> tuple[np.ndarray, np.ndarray]:
        """(n, nq), (n, nv): the reset state of each seed tuple (Gymnasium's reset noise)."""
        seeds = check_seeds(seeds)
        qpos = np.empty((len(seeds), self.model.nq))
        qvel = np.empty((len(seeds), self.model.nv))
        streams = self._streams
        for i, s in enumerate(seeds):
            qpos[i], qvel[i] = self.spec.draw_initial(streams.rng(s), self.init_qpos, self.init_qvel)
        return qpos, qvel

    def initial_states(self, seeds: Sequence[tuple[int, ...]]) -> np.ndarray:
        """(n, nstate) mjSTATE_FULLPHYSICS reset states (time 0), as rollout takes them."""
        qpos, qvel = self.initial_qpos_qvel(seeds)
        s = np.tile(self._state0, (len(qpos), 1))
        s[:, self._qpos_sl] = qpos
        s[:, self._qvel_sl] = qvel
        return s

    def _zero_cfrc(self, lead: tuple[int, ...]) -> np.ndarray | None:
        # after reset Gymnasium's cfrc_ext is zero: mj_resetData zeroes it, mj_forward skips
        # mj_rnePostConstraint
        return np.zeros((*lead, self.model.nbody, 6)) if self.spec.needs_cfrc else None

    # -- open loop --------------------------------------------------------------------
    def open_loop(self, actions: np.ndarray, seeds: Sequence[tuple[int, ...]],
                  horizon: int) -> np.ndarray:
        a, seeds, horizon = self._check_open_loop_args(actions, seeds, horizon)
        n = len(seeds)
        out = np.empty((horizon, n, self.obs_dim))
        qpos0, qvel0 = self.initial_qpos_qvel(seeds)
        out[0] = self.spec.observe(qpos0, qvel0, self._zero_cfrc((n,)))
        if horizon == 1 or n == 0:
            return out
        if self.spec.needs_cfrc:
            self._open_loop_per_world(a, qpos0, qvel0, out)
        else:
            self._open_loop_rollout(a, qpos0, qvel0, out)
        return out

    def _buffer(self, key: str, shape: tuple[int, ...]) -> np.ndarray:
        b = self._buffers.get(key)
        if b is None or b.shape != shape:
            b = np.empty(shape)
            self._buffers[key] = b
        return b

    def _open_loop_rollout(self, a, qpos0, qvel0, out) -> None:
        m, fs = self.model, self.frame_skip
        n, steps = qpos0.shape[0], a.shape[0]
        nstep = steps * fs
        ctrl = np.repeat(a, fs, axis=0)  # (nstep, nu): each action held for frame_skip mj_steps
        s0 = np.tile(self._state0, (n, 1))
        s0[:, self._qpos_sl] = qpos0
        s0[:, self._qvel_sl] = qvel0
        per_world = nstep * (self.nstate + m.nu) * 8
        group = int(max(1, min(n, self.memory_budget // max(per_world, 1))))
        for b in range(0, n, group):
            e = min(n, b + group)
            k = e - b
            state = self._buffer("state", (k, nstep, self.nstate))
            control = self._buffer("control", (k, nstep, m.nu))
            control[:] = ctrl
            self._rollout.rollout([m] * k, self._thread_data, np.ascontiguousarray(s0[b:e]),
                                  control, control_spec=CTRL_SPEC, skip_checks=True,
                                  nstep=nstep, state=state)
            sub = state[:, fs - 1::fs]  # (k, steps, nstate): the state after each env step
            obs = self.spec.observe(sub[..., self._qpos_sl], sub[..., self._qvel_sl], None)
            out[1:, b:e] = obs.transpose(1, 0, 2)

    def _slices(self, n: int, min_per_thread: int = 1) -> list[tuple[int, int]]:
        k = max(1, min(self.nthreads, n // max(min_per_thread, 1)))
        edges = np.linspace(0, n, k + 1).astype(int)
        return [(int(edges[i]), int(edges[i + 1])) for i in range(k) if edges[i + 1] > edges[i]]

    def _run_parallel(self, fn, slices) -> None:
        if len(slices) <= 1:
            for j, (lo, hi) in enumerate(slices):
                fn(j, lo, hi)
            return
        if self._executor is None:
            self._executor = concurrent.futures.ThreadPoolExecutor(
                max_workers=self.nthreads, thread_name_prefix="lumos-cpu")
        futures = [self._executor.submit(fn, j, lo, hi) for j, (lo, hi) in enumerate(slices)]
        for f in futures:
            f.result()

    def _open_loop_per_world(self, a, qpos0, qvel0, out) -> None:
        m, fs = self.model, self.frame_skip
        n, steps = qpos0.shape[0], a.shape[0]
        qpos = np.empty((steps, n, m.nq))
        qvel = np.empty((steps, n, m.nv))
        cfrc = np.empty((steps, n, m.nbody, 6))

        def work(j, lo, hi):
            d = self._thread_data[j]
            for i in range(lo, hi):
                # env.reset(): mj_resetData, set_state (qpos, qvel, mj_forward)
                mujoco.mj_resetData(m, d)
                d.qpos[:] = qpos0[i]
                d.qvel[:] = qvel0[i]
                mujoco.mj_forward(m, d)
                for t in range(steps):
                    # env.step(): ctrl, mj_step(frame_skip), mj_rnePostConstraint
                    d.ctrl[:] = a[t]
                    mujoco.mj_step(m, d, fs)
                    mujoco.mj_rnePostConstraint(m, d)
                    qpos[t, i] = d.qpos
                    qvel[t, i] = d.qvel
                    cfrc[t, i] = d.cfrc_ext

        self._run_parallel(work, self._slices(n))
        out[1:] = self.spec.observe(qpos, qvel, cfrc)

    # -- closed loop ------------------------------------------------------------------
    def _reset_world(self, i: int, seed: tuple[int, ...]) -> None:
        m, d = self.model, self._worlds[i]
        qpos, qvel = self.spec.draw_initial(seed_rng(seed), self.init_qpos, self.init_qvel)
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        mujoco.mj_forward(m, d)

    def _world_obs(self, idx: Sequence[int]) -> np.ndarray:
        ws = [self._worlds[i] for i in idx]
        qpos = np.array([d.qpos for d in ws]).reshape(len(ws), self.model.nq)
        qvel = np.array([d.qvel for d in ws]).reshape(len(ws), self.model.nv)
        cfrc = (np.array([d.cfrc_ext for d in ws]).reshape(len(ws), self.model.nbody, 6)
                if self.spec.needs_cfrc else None)
        return self.spec.observe(qpos, qvel, cfrc)

    def reset(self, seeds: Sequence[tuple[int, ...]]) -> np.ndarray:
        seeds = check_seeds(seeds)
        n = len(seeds)
        while len(self._worlds) < n:
            self._worlds.append(mujoco.MjData(self.model))
        del self._worlds[n:]
        for i, s in enumerate(seeds):
            self._reset_world(i, s)
        self._seeds = seeds
        self._episode = np.zeros(n, np.int64)
        self._elapsed = np.zeros(n, np.int64)
        self.final_obs = None
        return self._world_obs(range(n))

    def _track(self, d: mujoco.MjData) -> np.ndarray:
        if self.spec.track_xpos_body is not None:
            return d.xpos[self.spec.track_xpos_body, :2]
        return d.qpos[:self.spec.track_dim]

    def step(self, actions: np.ndarray):
        """See the class docstring (same-step auto-reset, `final_obs`)."""
        if self._seeds is None:
            raise RuntimeError("step() before reset()")
        n = len(self._seeds)
        a = self._check_step_actions(actions, n)
        m, fs, spec = self.model, self.frame_skip, self.spec
        before = np.empty((n, spec.track_dim))
        after = np.empty((n, spec.track_dim))
        qpos = np.empty((n, m.nq))
        qvel = np.empty((n, m.nv))
        cfrc = np.empty((n, m.nbody, 6)) if spec.needs_cfrc else None

        def work(j, lo, hi):
            for i in range(lo, hi):
                d = self._worlds[i]
                before[i] = self._track(d)
                d.ctrl[:] = a[i]
                mujoco.mj_step(m, d, fs)
                if cfrc is not None:
                    mujoco.mj_rnePostConstraint(m, d)
                    cfrc[i] = d.cfrc_ext
                after[i] = self._track(d)
                qpos[i] = d.qpos
                qvel[i] = d.qvel

        self._run_parallel(work, self._slices(n, min_per_thread=2))
        obs = spec.observe(qpos, qvel, cfrc)
        reward, terminated = spec.outcome(before, after, qpos, qvel, cfrc, a, self.dt)
        self._elapsed += 1
        truncated = self._elapsed >= self.max_episode_steps
        self.final_obs = obs.copy()
        for i in np.flatnonzero(terminated | truncated):
            self._episode[i] += 1
            self._elapsed[i] = 0
            self._reset_world(int(i), autoreset_seed(self._seeds[i], int(self._episode[i])))
            obs[i] = self._world_obs([int(i)])[0]
        return obs, np.asarray(reward, np.float64), terminated, truncated

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None
        if self._rollout is not None:
            self._rollout.close()
            self._rollout = None
        self._buffers.clear()


# ----------------------------------------------------------------------------------------
# Benchmark: python -m lumos_bridge.backend_cpu --bench
# ----------------------------------------------------------------------------------------

def bench(source: str = "halfcheetah", n: int = 256, nthreads: int = 2, horizon: int = 200,
          repeats: int = 3) -> dict:
    """env-steps/s of raw mujoco.rollout vs CpuSimulator.open_loop on the same job."""
    sim = CpuSimulator(source, nthreads)
    rng = np.random.default_rng(0)
    acts = rng.uniform(sim.act_low, sim.act_high, (horizon - 1, sim.act_dim))
    seeds = [(1, i) for i in range(n)]
    steps = n * (horizon - 1)
    m, fs = sim.model, sim.frame_skip
    s0 = sim.initial_states(seeds)
    ctrl = np.ascontiguousarray(np.broadcast_to(np.repeat(acts, fs, 0), (n, (horizon - 1) * fs, m.nu)))
    state = np.empty((n, (horizon - 1) * fs, sim.nstate))
    datas = [mujoco.MjData(m) for _ in range(nthreads)]
    raw, ours = [], []
    with mj_rollout.Rollout(nthread=nthreads if nthreads > 1 else 0) as r:
        for _ in range(repeats):
            t = time.perf_counter()
            r.rollout([m] * n, datas, s0, ctrl, control_spec=CTRL_SPEC, skip_checks=True,
                      nstep=(horizon - 1) * fs, state=state)
            raw.append(time.perf_counter() - t)
            t = time.perf_counter()
            sim.open_loop(acts, seeds, horizon)
            ours.append(time.perf_counter() - t)
    sim.close()
    res = {"source": source, "worlds": n, "threads": nthreads, "horizon": horizon,
           "raw_rollout_steps_per_s": steps / min(raw), "open_loop_steps_per_s": steps / min(ours)}
    res["overhead_pct"] = 100.0 * (min(ours) / min(raw) - 1.0)
    return res


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description="CPU backend benchmark")
    p.add_argument("--bench", action="store_true")
    p.add_argument("--source", default="halfcheetah")
    p.add_argument("--worlds", type=int, default=256)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--horizon", type=int, default=200)
    p.add_argument("--repeats", type=int, default=3)
    ns = p.parse_args(argv)
    res = bench(ns.source, ns.worlds, ns.threads, ns.horizon, ns.repeats)
    print(f"{res['source']}: {res['worlds']} worlds, {res['threads']} threads, horizon "
          f"{res['horizon']}: raw rollout {res['raw_rollout_steps_per_s']:.0f} env-steps/s, "
          f"open_loop {res['open_loop_steps_per_s']:.0f} env-steps/s "
          f"({res['overhead_pct']:+.1f} %)")


if __name__ == "__main__":
    main()
