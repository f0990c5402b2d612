"""Warp backend: a batch of MuJoCo worlds of one source task, stepped by mujoco-warp.

`WarpSimulator(source, device=...)` implements the `Simulator` API (see `sources.Simulator`)
exactly like `backend_cpu.CpuSimulator` for the role "source"; `tasks.make_simulator(...,
backend="warp")` wraps it with a task's transformation for the role "target" (the
transformation runs on the host, on the float64 copy of the source observation).

How it works
------------
* One `mujoco_warp` Data holds one world per rollout (nworld = len(seeds) of the call; it
  is allocated on the first call of that size and kept until a call of another size).
* Initial states are drawn on the host with the SAME code as the CPU backend
  (`SourceSpec.draw_initial(seed_rng(seed), init_qpos, init_qvel)`), then `reset_data` +
  qpos/qvel uploaded: same seeds -> same initial states (rounded to float32 on the device).
  obs[0] is computed on the host from the exact float64 initial state (it is the CPU
  backend's obs[0] bit for bit; Ant's cfrc_ext is zero after a reset, as in Gymnasium).
* One env step on the device = a `set ctrl` kernel (open loop: row t of the action
  sequence, uploaded once per call; the step index lives on the device) + frame_skip
  `mujoco_warp.step` + (Ant) `rne_postconstraint`, exactly Gymnasium's mj_step(frame_skip)
  + mj_rnePostConstraint, + one `gather` kernel that writes the observation (with
  Gymnasium's clipping), the per-world overflow bitmask and, in closed loop, what the reward
  needs, into one (nworld, k) float32 device buffer. On CUDA that whole env step is one CUDA
  graph. Then ONE device->host copy per env step (into a pinned buffer).
  `iter_open_loop` yields those float32 host rows step by step (for a publisher that writes
  them straight into a loaned shared-memory sample); `open_loop` collects them into the
  API's (horizon, n, obs_dim) float64 array.
* Precision: mujoco-warp computes in float32, the CPU backend (and Gymnasium) in float64.
  Trajectories agree to float32 rounding at first and then drift apart like any two
  floating-point simulations of a chaotic system (see tests/test_warp_parity.py).
* Contacts: nconmax (per world, shared pool of nconmax * nworld) and njmax (per world) are
  sized from per-world contact / constraint counts MEASURED on the CPU (MuJoCo C, random
  actions from seeded reset states, every substep; `measure_contacts`): nconmax =
  max(#geom pairs that can collide, ceil(1.5 * max ncon) + 2), njmax = ceil(1.5 * max nefc)
  + 8, unless given. Every env step's gathered row carries mujoco-warp's sticky per-world
  overflow bitmask (`Data.overflow`: nefc > njmax, contact/broadphase pool full, CCD, ...).
  Any capacity overflow raises `WarpOverflowError` naming the worlds, the flags and the
  sizes to raise -- a result is never returned from an overflowed batch. Hitting the solver
  iteration limit (ITERATIONS / LS_ITERATIONS flags) is not an overflow (MuJoCo C stops at
  its iteration limit too) and is counted in `self.iteration_limit_hits` only.
* Closed loop (`reset`/`step`): same-step auto-reset, `final_obs`, reward and termination
  exactly as CpuSimulator (reward/termination computed on the host from the gathered
  float32 state with `SourceSpec.outcome`; the forward-reward position of the previous step
  is kept on the host, which is what Gymnasium reads as "before": the position at the end
  of the previous step, or the reset state's). Auto-reset worlds are reset on the device
  with `reset_data(reset=mask)` and their new states uploaded.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence

import mujoco
import numpy as np

import warp as wp
import mujoco_warp as mjw
from mujoco_warp._src.types import OverflowType

from .sources import (MAX_EPISODE_STEPS, Simulator, SourceSpec, autoreset_seed,
                      check_seeds, load_model, seed_rng, source_spec)

#: capacity overflows: results of a world with one of these set are wrong
FATAL_OVERFLOW = int(OverflowType.ALL) & ~int(OverflowType.ITERATIONS) & ~int(
    OverflowType.LS_ITERATIONS)
ITER_FLAGS = int(OverflowType.ITERATIONS) | int(OverflowType.LS_ITERATIONS)

_KIND_QPOS, _KIND_QVEL, _KIND_CFRC, _KIND_XPOS, _KIND_OVERFLOW = 0, 1, 2, 3, 4
_BIG = 3.0e38


class WarpOverflowError(RuntimeError):
    """mujoco-warp ran out of contact / constraint capacity: the batch's results are void."""


def _flag_names(mask: int) -> str:
    return ", ".join(f.name for f in OverflowType
                     if f.value and not (f.value & (f.value - 1)) and mask & f.value)


# ----------------------------------------------------------------------------------------
# Kernels
# ----------------------------------------------------------------------------------------

@wp.kernel
def _gather(qpos: wp.array2d(dtype=wp.float32), qvel: wp.array2d(dtype=wp.float32),
            cfrc: wp.array2d(dtype=wp.spatial_vector), xpos: wp.array2d(dtype=wp.vec3),
            overflow: wp.array(dtype=wp.int32),
            kind: wp.array(dtype=wp.int32), index: wp.array(dtype=wp.int32),
            comp: wp.array(dtype=wp.int32), lo: wp.array(dtype=wp.float32),
            hi: wp.array(dtype=wp.float32), out: wp.array2d(dtype=wp.float32)):
    w, k = wp.tid()
    kd = kind[k]
    v = wp.float32(0.0)
    if kd == 0:
        v = qpos[w, index[k]]
    elif kd == 1:
        v = qvel[w, index[k]]
    elif kd == 2:
        v = cfrc[w, index[k]][comp[k]]
    elif kd == 3:
        v = xpos[w, index[k]][comp[k]]
    else:
        v = wp.float32(overflow[w])
    out[w, k] = wp.clamp(v, lo[k], hi[k])


@wp.kernel
def _set_ctrl_row(actions: wp.array2d(dtype=wp.float32), t: wp.array(dtype=wp.int32),
                  ctrl: wp.array2d(dtype=wp.float32)):
    w, j = wp.tid()
    ctrl[w, j] = actions[t[0], j]


@wp.kernel
def _advance(t: wp.array(dtype=wp.int32)):
    t[0] = t[0] + 1


@wp.kernel
def _set_rows(mask: wp.array(dtype=wp.int32), qpos_new: wp.array2d(dtype=wp.float32),
              qvel_new: wp.array2d(dtype=wp.float32), nq: int, nv: int,
              qpos: wp.array2d(dtype=wp.float32), qvel: wp.array2d(dtype=wp.float32)):
    w = wp.tid()
    if mask[w] != 0:
        for i in range(nq):
            qpos[w, i] = qpos_new[w, i]
        for i in range(nv):
            qvel[w, i] = qvel_new[w, i]


# ----------------------------------------------------------------------------------------
# Contact sizing
# ----------------------------------------------------------------------------------------

def collision_pairs(m: mujoco.MjModel) -> int:
    """Number of geom pairs that MuJoCo's contype/conaffinity/parent filters let collide
    (plus explicit <pair>s): an upper bound of the broadphase's candidates per world."""
    n = 0
    g_body = m.geom_bodyid
    parent = m.body_parentid
    filterparent = not (m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    for i in range(m.ngeom):
        for j in range(i + 1, m.ngeom):
            bi, bj = g_body[i], g_body[j]
            if bi == bj:
                continue
            if not ((m.geom_contype[i] & m.geom_conaffinity[j])
                    or (m.geom_contype[j] & m.geom_conaffinity[i])):
                continue
            root_i, root_j = m.body_weldid[bi], m.body_weldid[bj]
            if root_i == root_j:
                continue
            if filterparent and root_i != 0 and root_j != 0 and (
                    m.body_weldid[parent[root_i]] == root_j
                    or m.body_weldid[parent[root_j]] == root_i):
                continue
            n += 1
    return n + int(m.npair)


def measure_contacts(spec: SourceSpec, worlds: int = 16, steps: int = 200,
                     seed: int = 0) -> dict:
    """Max / mean per-world ncon and nefc over every substep of `worlds` open-loop rollouts
    with uniform-random actions from seeded reset states (MuJoCo C, float64)."""
    m = mujoco.MjModel.from_xml_path(spec.xml_path)
    d = mujoco.MjData(m)
    init_qpos, init_qvel = d.qpos.copy(), d.qvel.copy()
    rng = np.random.default_rng(seed)
    low, high = m.actuator_ctrlrange.T
    max_ncon = max_nefc = 0
    sum_ncon = sum_nefc = 0
    count = 0
    for w in range(worlds):
        qpos, qvel = spec.draw_initial(seed_rng((seed, w)), init_qpos, init_qvel)
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        mujoco.mj_forward(m, d)
        for _ in range(steps):
            d.ctrl[:] = rng.uniform(low, high)
            for _ in range(spec.frame_skip):
                mujoco.mj_step(m, d)
                max_ncon, max_nefc = max(max_ncon, d.ncon), max(max_nefc, d.nefc)
                sum_ncon += d.ncon
                sum_nefc += d.nefc
                count += 1
    return {"worlds": worlds, "steps": steps, "max_ncon": int(max_ncon),
            "max_nefc": int(max_nefc), "mean_ncon": sum_ncon / max(count, 1),
            "mean_nefc": sum_nefc / max(count, 1), "collision_pairs": collision_pairs(m)}


def size_contacts(measured: dict, margin: float = 1.5) -> tuple[int, int]:
    """(nconmax per world, njmax per world) from `measure_contacts` results."""
    nconmax = max(measured["collision_pairs"], int(math.ceil(margin * measured["max_ncon"])) + 2, 1)
    njmax = max(int(math.ceil(margin * measured["max_nefc"])) + 8, 8)
    return int(nconmax), int(njmax)


# ----------------------------------------------------------------------------------------
# The simulator
# ----------------------------------------------------------------------------------------

class WarpSimulator(Simulator):
    """A source task on mujoco-warp (see the module docstring).

    device: a warp device ("cpu", "cuda", "cuda:0"); None: $LUMOS_WARP_DEVICE if set, else
    warp's default (CUDA if present).
    nconmax / njmax: per-world contact and constraint capacity; None: sized from a CPU
    measurement (`measure_contacts`, `size_contacts`, stored in `self.contact_sizing`).
    graph: capture each env step in a CUDA graph (None: on CUDA devices only).
    The closed-loop API (`reset`, `step`, `final_obs`) is CpuSimulator's.
    """

    def __init__(self, source: str | SourceSpec, device: str | None = None, *,
                 task: str | None = None, role: str = "source",
                 max_episode_steps: int = MAX_EPISODE_STEPS, nconmax: int | None = None,
                 njmax: int | None = None, contact_margin: float = 1.5,
                 graph: bool | None = None, quiet: bool = True):
        spec = source_spec(source) if isinstance(source, str) else source
        self.spec = spec
        self.source = spec.name
        self.task = task or spec.name
        self.role = role
        self.frame_skip = spec.frame_skip
        self.max_episode_steps = int(max_episode_steps)
        if quiet:  # no per-kernel "Module ... load" lines
            wp.config.quiet = True
            wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
        wp.init()
        self.device = wp.get_device(device or os.environ.get("LUMOS_WARP_DEVICE") or None)
        self.model, self.act_low, self.act_high, self.init_qpos, self.init_qvel = load_model(spec)
        m = self.model
        self.obs_dim = spec.obs_dim
        self.act_dim = spec.act_dim
        self.dt = m.opt.timestep * self.frame_skip
        self.contact_sizing: dict = {}
        if nconmax is None or njmax is None:
            measured = measure_contacts(spec)
            c, j = size_contacts(measured, contact_margin)
            self.contact_sizing = dict(measured, margin=contact_margin)
            nconmax = c if nconmax is None else nconmax
            njmax = j if njmax is None else njmax
        self.nconmax, self.njmax = int(nconmax), int(njmax)
        self.contact_sizing.update(nconmax=self.nconmax, njmax=self.njmax)
        self.use_graph = self.device.is_cuda if graph is None else bool(graph)
        with wp.ScopedDevice(self.device):
            self.wm = mjw.put_model(m)
        self._layout_obs = self._layout(closed=False)
        self._layout_closed = self._layout(closed=True)
        self._n = -1
        self.iteration_limit_hits = 0
        # closed loop
        self._seeds: list[tuple[int, ...]] | None = None
        self._episode = np.zeros(0, np.int64)
        self._elapsed = np.zeros(0, np.int64)
        self._track_prev: np.ndarray | None = None
        self.final_obs = None

    # -- layout of the gathered rows -----------------------------------------------------
    def _layout(self, closed: bool) -> dict:
        """Columns of the gathered row: obs, [track, qpos, qvel, cfrc], overflow."""
        m, spec = self.model, self.spec
        cols: list[tuple[int, int, int, float, float]] = []
        name = spec.name
        if name == "swimmer":
            obs = [(_KIND_QPOS, i, 0) for i in range(2, m.nq)] + [(_KIND_QVEL, i, 0) for i in range(m.nv)]
            cols += [(k, i, c, -_BIG, _BIG) for k, i, c in obs]
        elif name in ("halfcheetah", "walker2d"):
            cols += [(_KIND_QPOS, i, 0, -_BIG, _BIG) for i in range(1, m.nq)]
            lim = 10.0 if name == "walker2d" else _BIG
            cols += [(_KIND_QVEL, i, 0, -lim, lim) for i in range(m.nv)]
        elif name == "ant":
            cols += [(_KIND_QPOS, i, 0, -_BIG, _BIG) for i in range(2, m.nq)]
            cols += [(_KIND_QVEL, i, 0, -_BIG, _BIG) for i in range(m.nv)]
            cols += [(_KIND_CFRC, b, c, -1.0, 1.0) for b in range(1, m.nbody) for c in range(6)]
        elif name == "invertedpendulum":
            cols += [(_KIND_QPOS, i, 0, -_BIG, _BIG) for i in range(m.nq)]
            cols += [(_KIND_QVEL, i, 0, -_BIG, _BIG) for i in range(m.nv)]
        elif name == "invertedpendulum-masked":
            cols += [(_KIND_QPOS, 1, 0, -_BIG, _BIG), (_KIND_QVEL, 1, 0, -_BIG, _BIG)]
        else:
            raise RuntimeError(f"no device observation layout for source '{name}'")
        if len(cols) != spec.obs_dim:
            raise RuntimeError(f"{name}: device layout has {len(cols)} columns, obs_dim {spec.obs_dim}")
        lay = {"obs": slice(0, spec.obs_dim)}
        if closed:
            s = len(cols)
            if spec.track_xpos_body is not None:
                cols += [(_KIND_XPOS, spec.track_xpos_body, c, -_BIG, _BIG) for c in range(2)]
            else:
                cols += [(_KIND_QPOS, i, 0, -_BIG, _BIG) for i in range(spec.track_dim)]
            lay["track"] = slice(s, len(cols))
            s = len(cols)
            cols += [(_KIND_QPOS, i, 0, -_BIG, _BIG) for i in range(m.nq)]
            lay["qpos"] = slice(s, len(cols))
            s = len(cols)
            cols += [(_KIND_QVEL, i, 0, -_BIG, _BIG) for i in range(m.nv)]
            lay["qvel"] = slice(s, len(cols))
            if spec.needs_cfrc:
                s = len(cols)
                cols += [(_KIND_CFRC, b, c, -_BIG, _BIG) for b in range(m.nbody) for c in range(6)]
                lay["cfrc"] = slice(s, len(cols))
        lay["overflow"] = len(cols)
        cols.append((_KIND_OVERFLOW, 0, 0, -_BIG, _BIG))
        arr = np.array(cols, dtype=np.float64)
        with wp.ScopedDevice(self.device):
            lay["dev"] = [wp.array(arr[:, 0].astype(np.int32), dtype=wp.int32),
                          wp.array(arr[:, 1].astype(np.int32), dtype=wp.int32),
                          wp.array(arr[:, 2].astype(np.int32), dtype=wp.int32),
                          wp.array(arr[:, 3].astype(np.float32), dtype=wp.float32),
                          wp.array(arr[:, 4].astype(np.float32), dtype=wp.float32)]
        lay["width"] = len(cols)
        return lay

    # -- device data ---------------------------------------------------------------------
    def _ensure(self, n: int) -> None:
        """Allocates the device data and buffers for n worlds (kept while n is unchanged)."""
        if n == self._n:
            return
        self._n = -1
        self._graph_open = self._graph_closed = None
        m = self.model
        with wp.ScopedDevice(self.device):
            self.d = mjw.make_data(m, nworld=n, nconmax=self.nconmax, njmax=self.njmax)
            pinned = self.device.is_cuda
            self._qpos_stage = wp.empty((n, m.nq), dtype=wp.float32, device="cpu", pinned=pinned)
            self._qvel_stage = wp.empty((n, m.nv), dtype=wp.float32, device="cpu", pinned=pinned)
            self._mask_stage = wp.empty(n, dtype=wp.int32, device="cpu", pinned=pinned)
            self._ctrl_stage = wp.empty((n, m.nu), dtype=wp.float32, device="cpu", pinned=pinned)
            self._qpos_new = wp.empty((n, m.nq), dtype=wp.float32)
            self._qvel_new = wp.empty((n, m.nv), dtype=wp.float32)
            self._mask = wp.empty(n, dtype=wp.int32)
            self._t = wp.zeros(1, dtype=wp.int32)
            self._actions = wp.zeros((1, m.nu), dtype=wp.float32)
            self._out_obs = wp.empty((n, self._layout_obs["width"]), dtype=wp.float32)
            self._out_closed = wp.empty((n, self._layout_closed["width"]), dtype=wp.float32)
            self._host_obs = wp.empty((n, self._layout_obs["width"]), dtype=wp.float32,
                                      device="cpu", pinned=pinned)
            self._host_closed = wp.empty((n, self._layout_closed["width"]), dtype=wp.float32,
                                         device="cpu", pinned=pinned)
        self._n = n

    def _physics(self) -> None:
        for _ in range(self.frame_skip):
            mjw.step(self.wm, self.d)
        if self.spec.needs_cfrc:
            mjw.rne_postconstraint(self.wm, self.d)

    def _launch_gather(self, lay: dict, out) -> None:
        d = self.d
        wp.launch(_gather, dim=(self._n, lay["width"]),
                  inputs=[d.qpos, d.qvel, d.cfrc_ext, d.xpos, d.overflow, *lay["dev"]],
                  outputs=[out])

    def _open_body(self) -> None:
        wp.launch(_set_ctrl_row, dim=(self._n, self.model.nu),
                  inputs=[self._actions, self._t], outputs=[self.d.ctrl])
        self._physics()
        self._launch_gather(self._layout_obs, self._out_obs)
        wp.launch(_advance, dim=1, inputs=[self._t])

    def _closed_body(self) -> None:
        self._physics()
        self._launch_gather(self._layout_closed, self._out_closed)

    def _run(self, which: str) -> None:
        body = self._open_body if which == "open" else self._closed_body
        if not self.use_graph:
            body()
            return
        attr = "_graph_open" if which == "open" else "_graph_closed"
        g = getattr(self, attr)
        if g is None:
            try:
                with wp.ScopedCapture(device=self.device) as cap:
                    body()
            except Exception as e:  # noqa: BLE001 (e.g. an allocation warp cannot capture)
                import warnings

                warnings.warn(f"CUDA graph capture failed ({e!r}); stepping without graphs")
                self.use_graph = False  # the captured launches did not run: run them now
                body()
                return
            g = cap.graph
            setattr(self, attr, g)
        wp.capture_launch(g)

    def _download(self, dev, host) -> np.ndarray:
        wp.copy(host, dev)
        wp.synchronize_device(self.device)
        return host.numpy()

    def _check_overflow(self, flags: np.ndarray, where: str) -> None:
        f = flags.astype(np.int64)
        bad = np.flatnonzero(f & FATAL_OVERFLOW)
        if bad.size:
            mask = int(np.bitwise_or.reduce(f[bad]))
            raise WarpOverflowError(
                f"mujoco-warp overflow in {bad.size} of {len(f)} worlds ({where}; first "
                f"world {int(bad[0])}): {_flag_names(mask & FATAL_OVERFLOW)}; sizes nconmax="
                f"{self.nconmax}/world (pool {self.nconmax * self._n}), njmax={self.njmax}/world "
                f"(measured: {self.contact_sizing or 'given'}); raise nconmax/njmax or "
                f"contact_margin -- the batch's observations are discarded")
        self.iteration_limit_hits += int(np.count_nonzero(f & ITER_FLAGS))

    def _upload_states(self, qpos: np.ndarray, qvel: np.ndarray, mask: np.ndarray | None) -> None:
        """reset_data (all worlds or the masked ones) + qpos/qvel of those worlds."""
        n = self._n
        self._qpos_stage.numpy()[:] = qpos
        self._qvel_stage.numpy()[:] = qvel
        with wp.ScopedDevice(self.device):
            wp.copy(self._qpos_new, self._qpos_stage)
            wp.copy(self._qvel_new, self._qvel_stage)
            if mask is None:
                mjw.reset_data(self.wm, self.d)
                self._mask.fill_(1)
            else:
                self._mask_stage.numpy()[:] = mask
                wp.copy(self._mask, self._mask_stage)
                mjw.reset_data(self.wm, self.d, reset=self._mask)
            wp.launch(_set_rows, dim=n,
                      inputs=[self._mask, self._qpos_new, self._qvel_new, self.model.nq,
                              self.model.nv],
                      outputs=[self.d.qpos, self.d.qvel])

    # -- initial states ------------------------------------------------------------------
    def initial_qpos_qvel(self, seeds: Sequence[tuple[int, ...]]) -> tuple[np.ndarray, np.ndarray]:
        """(n, nq), (n, nv) float64: CpuSimulator.initial_qpos_qvel, same draws."""
        seeds = check_seeds(seeds)
        qpos = np.empty((len(seeds), self.model.nq))
        qvel = np.empty((len(seeds), self.model.nv))
        for i, s in enumerate(seeds):
            qpos[i], qvel[i] = self.spec.draw_initial(seed_rng(s), self.init_qpos, self.init_qvel)
        return qpos, qvel

    def _zero_cfrc(self, lead: tuple[int, ...]) -> np.ndarray | None:
        return np.zeros((*lead, self.model.nbody, 6)) if self.spec.needs_cfrc else None

    # -- open loop -----------------------------------------------------------------------
    def iter_open_loop(self, actions: np.ndarray, seeds: Sequence[tuple[int, ...]],
                       horizon: int) -> Iterator[tuple[int, np.ndarray]]:
        """Yields (t, obs_t) for t = 0..horizon-1; obs_t is (n, obs_dim): float64 for t = 0
        (host, exact), else a float32 view of the pinned host buffer of this env step, valid
        until the next iteration. Raises WarpOverflowError on any capacity overflow."""
        a, seeds, horizon = self._check_open_loop_args(actions, seeds, horizon)
        n = len(seeds)
        qpos0, qvel0 = self.initial_qpos_qvel(seeds)
        yield 0, self.spec.observe(qpos0, qvel0, self._zero_cfrc((n,)))
        if horizon == 1 or n == 0:
            return
        self._ensure(n)
        self._seeds = None  # the closed-loop worlds are overwritten
        with wp.ScopedDevice(self.device):
            steps = a.shape[0]
            if self._actions.shape[0] < steps:
                self._actions = wp.zeros((max(steps, 2 * self._actions.shape[0]), self.model.nu),
                                         dtype=wp.float32)
                self._graph_open = None  # the graph holds the old buffer's address
            a32 = np.zeros((self._actions.shape[0], self.model.nu), np.float32)
            a32[:steps] = a
            self._actions.assign(a32)
            self._upload_states(qpos0, qvel0, None)
            self._t.zero_()
            ov = self._layout_obs["overflow"]
            for t in range(1, horizon):
                self._run("open")
                host = self._download(self._out_obs, self._host_obs)
                self._check_overflow(host[:, ov], f"open loop, env step {t}")
                yield t, host[:, self._layout_obs["obs"]]

    def open_loop(self, actions: np.ndarray, seeds: Sequence[tuple[int, ...]],
                  horizon: int) -> np.ndarray:
        a, seeds, horizon = self._check_open_loop_args(actions, seeds, horizon)
        out = np.empty((horizon, len(seeds), self.obs_dim))
        for t, obs in self.iter_open_loop(a, seeds, horizon):
            out[t] = obs
        return out

    # -- closed loop ---------------------------------------------------------------------
    def _track_of(self, qpos: np.ndarray) -> np.ndarray:
        # Ant tracks body 1's xpos[:2]; after a reset (mj_forward) a free joint's body xpos
        # is qpos[0:3] exactly.
        if self.spec.track_xpos_body is not None:
            return qpos[..., :2].copy()
        return qpos[..., :self.spec.track_dim].copy()

    def reset(self, seeds: Sequence[tuple[int, ...]]) -> np.ndarray:
        seeds = check_seeds(seeds)
        n = len(seeds)
        qpos, qvel = self.initial_qpos_qvel(seeds)
        if n:
            self._ensure(n)
            self._upload_states(qpos, qvel, None)
        self._seeds = seeds
        self._episode = np.zeros(n, np.int64)
        self._elapsed = np.zeros(n, np.int64)
        self._track_prev = self._track_of(qpos)
        self.final_obs = None
        return self.spec.observe(qpos, qvel, self._zero_cfrc((n,)))

    def step(self, actions: np.ndarray):
        """See CpuSimulator.step (same-step auto-reset, `final_obs`)."""
        if self._seeds is None:
            raise RuntimeError("step() before reset() (or an open_loop call since)")
        n = len(self._seeds)
        a = self._check_step_actions(actions, n)
        spec, lay = self.spec, self._layout_closed
        if n == 0:
            z = np.zeros((0, self.obs_dim))
            self.final_obs = z
            return z, np.zeros(0), np.zeros(0, bool), np.zeros(0, bool)
        self._ctrl_stage.numpy()[:] = a
        with wp.ScopedDevice(self.device):
            wp.copy(self.d.ctrl, self._ctrl_stage)
            self._run("closed")
            host = self._download(self._out_closed, self._host_closed).astype(np.float64)
        self._check_overflow(host[:, lay["overflow"]], "closed-loop step")
        obs = host[:, lay["obs"]].copy()
        after = host[:, lay["track"]]
        qpos, qvel = host[:, lay["qpos"]], host[:, lay["qvel"]]
        cfrc = host[:, lay["cfrc"]].reshape(n, self.model.nbody, 6) if spec.needs_cfrc else None
        reward, terminated = spec.outcome(self._track_prev, after, qpos, qvel, cfrc, a, self.dt)
        self._track_prev = after.copy()
        self._elapsed += 1
        truncated = self._elapsed >= self.max_episode_steps
        self.final_obs = obs.copy()
        done = np.flatnonzero(terminated | truncated)
        if done.size:
            mask = np.zeros(n, np.int32)
            qn = np.zeros((n, self.model.nq))
            vn = np.zeros((n, self.model.nv))
            for i in done:
                self._episode[i] += 1
                self._elapsed[i] = 0
                qn[i], vn[i] = spec.draw_initial(
                    seed_rng(autoreset_seed(self._seeds[i], int(self._episode[i]))),
                    self.init_qpos, self.init_qvel)
                mask[i] = 1
            self._upload_states(qn, vn, mask)
            obs[done] = spec.observe(qn[done], vn[done], self._zero_cfrc((done.size,)))
            self._track_prev[done] = self._track_of(qn[done])
        return obs, np.asarray(reward, np.float64), terminated, truncated

    def close(self) -> None:
        self._graph_open = self._graph_closed = None
        self.d = None
        self._n = -1
