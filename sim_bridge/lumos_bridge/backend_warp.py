"""Warp backend: a batch of MuJoCo worlds of one source task, stepped by mujoco-warp.

`WarpSimulator(source, device=...)` implements the `Simulator` API (see `sources.Simulator`)
exactly like `backend_cpu.CpuSimulator` for the role "source"; `tasks.make_simulator(...,
backend="warp")` wraps it with a task's transformation for the role "target" (the
transformation runs on the host, on the float64 copy of the source observation).

How it works
------------
* One `mujoco_warp` Data holds one world per rollout (nworld = len(seeds) of the call; it
  is allocated on the first call of that size and kept until a call of another size).
* Initial states (`reset_draw="counter"`, the default): a counter-based generator, one
  SplitMix64 stream per rollout keyed by a hash of its seed tuple (`counter_words`,
  `counter_draw`): the k-th number of rollout i is a pure function of (seed tuple i, k), so
  all worlds are drawn at once by one device kernel (`_draw_reset`), in any batch
  composition or order, and the same tuple gives the same state on every call (a re-issued
  chunk reproduces its samples exactly). Same distribution as Gymnasium's reset_model
  (uniform qpos noise, uniform or normal qvel noise, scale per task), not the same numbers
  as the CPU backend's per-world PCG64 streams (`seed_rng`): source and target of one run
  use one backend. The draw is float64, rounded once to the device's float32 state; obs[0]
  is gathered on the device from that state. The closed loop draws the same numbers with
  the numpy reference (`counter_draw`) on the host. `reset_draw="pcg64"`: the CPU
  backend's draws (`SourceSpec.draw_initial(seed_rng(seed))`, one Python call per world,
  ~28 us each; obs[0] from the exact float64 state), for parity tests against the CPU backend.
* One env step on the device = a `set ctrl` kernel (open loop: row t of the action
  sequence, uploaded once per call; the step index lives on the device) + frame_skip
  `mujoco_warp.step` + (Ant) `rne_postconstraint`, exactly Gymnasium's mj_step(frame_skip)
  + mj_rnePostConstraint, + one `gather` kernel that writes the observation (with
  Gymnasium's clipping), the per-world overflow bitmask and, in closed loop, what the reward
  needs, into one (nworld, k) float32 device buffer. On CUDA that whole env step is one CUDA
  graph. Then ONE device->host copy per env step (into a pinned buffer).
  `iter_open_loop` yields those float32 host rows step by step (for a publisher that writes
  them straight into a loaned shared-memory sample); on CUDA it is double-buffered (two
  output buffers, two pinned host buffers, two graphs): env step t+1 is queued on the GPU
  before the host is handed the rows of env step t. `open_loop` collects them into the API's
  (horizon, n, obs_dim) float64 array.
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


# Counter-based initial-state generator (see the module docstring). Constants: SplitMix64's.
_GOLDEN = 0x9E3779B97F4A7C15
_KEY0 = 0x6C756D6F73574152  # "lumosWAR"
_INV53 = 1.0 / 9007199254740992.0  # 2**-53


@wp.func
def _mix64(x: wp.uint64) -> wp.uint64:
    x = (x ^ (x >> wp.uint64(30))) * wp.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> wp.uint64(27))) * wp.uint64(0x94D049BB133111EB)
    return x ^ (x >> wp.uint64(31))


@wp.func
def _uniform01(key: wp.uint64, k: int) -> wp.float64:
    x = _mix64(key + wp.uint64(0x9E3779B97F4A7C15) * wp.uint64(k + 1))
    return wp.float64(x >> wp.uint64(11)) * wp.float64(1.0 / 9007199254740992.0)


@wp.kernel
def _draw_reset(words: wp.array2d(dtype=wp.uint64), nwords: wp.array(dtype=wp.int32),
                mask: wp.array(dtype=wp.int32), use_mask: int,
                init_qpos: wp.array(dtype=wp.float64), init_qvel: wp.array(dtype=wp.float64),
                scale: wp.float64, normal: int, nbody: int,
                qpos: wp.array2d(dtype=wp.float32), qvel: wp.array2d(dtype=wp.float32),
                cfrc: wp.array2d(dtype=wp.spatial_vector)):
    w = wp.tid()
    if use_mask != 0:
        if mask[w] == 0:
            return
    key = wp.uint64(0x6C756D6F73574152)
    for j in range(nwords[w]):
        key = _mix64((key ^ words[w, j]) + wp.uint64(0x9E3779B97F4A7C15))
    nq = init_qpos.shape[0]
    nv = init_qvel.shape[0]
    lo = -scale
    span = scale + scale
    for i in range(nq):
        qpos[w, i] = wp.float32(init_qpos[i] + (lo + span * _uniform01(key, i)))
    if normal == 0:
        for i in range(nv):
            qvel[w, i] = wp.float32(init_qvel[i] + (lo + span * _uniform01(key, nq + i)))
    else:
        for p in range((nv + 1) // 2):
            u1 = _uniform01(key, nq + 2 * p)
            u2 = _uniform01(key, nq + 2 * p + 1)
            r = wp.sqrt(wp.float64(-2.0) * wp.log(wp.float64(1.0) - u1))
            th = wp.float64(6.283185307179586) * u2
            qvel[w, 2 * p] = wp.float32(init_qvel[2 * p] + scale * (r * wp.cos(th)))
            if 2 * p + 1 < nv:
                qvel[w, 2 * p + 1] = wp.float32(init_qvel[2 * p + 1] + scale * (r * wp.sin(th)))
    for b in range(nbody):  # Gymnasium's cfrc_ext after a reset: zero
        cfrc[w, b] = wp.spatial_vector()


def counter_words(seeds) -> tuple[np.ndarray, np.ndarray]:
    """Seed tuples as ((n, L) uint64 words, (n,) int32 lengths) for the counter generator.

    `seeds`: a sequence of tuples of non-negative ints (validated like `check_seeds`), or an
    (n, L) integer ndarray, one tuple per row (validated vectorised: no per-world Python).
    """
    if isinstance(seeds, np.ndarray):
        a = seeds
        if a.ndim != 2 or a.shape[1] < 1 or a.dtype.kind not in "iu":
            raise ValueError(f"seed array must be (n, L >= 1) integers, got shape {a.shape} "
                             f"dtype {a.dtype}")
        if a.dtype.kind == "i" and a.size and int(a.min()) < 0:
            raise ValueError("seed array has negative entries; need non-negative ints")
        words = np.ascontiguousarray(a, dtype=np.uint64)
        return words, np.full(a.shape[0], a.shape[1], np.int32)
    seeds = check_seeds(seeds)
    n = len(seeds)
    width = max((len(t) for t in seeds), default=1)
    words = np.zeros((n, width), np.uint64)
    lens = np.empty(n, np.int32)
    for i, t in enumerate(seeds):
        words[i, :len(t)] = [int(x) & ((1 << 64) - 1) for x in t]
        lens[i] = len(t)
    return words, lens


def _mix64_np(x: np.ndarray) -> np.ndarray:
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def counter_draw(spec: SourceSpec, words: np.ndarray, lens: np.ndarray,
                 init_qpos: np.ndarray, init_qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Host (numpy) reference of `_draw_reset`: (n, nq), (n, nv) float64 initial states.

    Integer hashing and the uniform draws are bitwise the device's; normal draws go through
    libm's log/cos/sin here and the device's there (agreement ~1e-16, then both are rounded
    to float32 for the simulation).
    """
    n, nq, nv = words.shape[0], init_qpos.size, init_qvel.size
    g = np.uint64(_GOLDEN)
    with np.errstate(over="ignore"):
        key = np.full(n, _KEY0, np.uint64)
        for j in range(words.shape[1]):
            new = _mix64_np((key ^ words[:, j]) + g)
            key = np.where(j < lens, new, key)
        count = nq + (nv if spec.qvel_noise == "uniform" else 2 * ((nv + 1) // 2))
        ctr = np.arange(1, count + 1, dtype=np.uint64) * g
        x = _mix64_np(key[:, None] + ctr[None, :])
    u = (x >> np.uint64(11)).astype(np.float64) * _INV53
    s = float(spec.noise_scale)
    lo, span = -s, s + s
    qpos = init_qpos + (lo + span * u[:, :nq])
    if spec.qvel_noise == "uniform":
        qvel = init_qvel + (lo + span * u[:, nq:nq + nv])
    else:
        u1, u2 = u[:, nq::2], u[:, nq + 1::2]
        r = np.sqrt(-2.0 * np.log(1.0 - u1))
        th = 6.283185307179586 * u2
        z = np.empty((n, 2 * u1.shape[1]))
        z[:, 0::2], z[:, 1::2] = r * np.cos(th), r * np.sin(th)
        qvel = init_qvel + s * z[:, :nv]
    return qpos, qvel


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


_MEASURED: dict[tuple, dict] = {}


def measure_contacts(spec: SourceSpec, worlds: int = 16, steps: int = 200,
                     seed: int = 0) -> dict:
    """Max / mean per-world ncon and nefc over every substep of `worlds` open-loop rollouts
    with uniform-random actions from seeded reset states (MuJoCo C, float64). Deterministic,
    so it is measured once per process and arguments (a simulator process builds one
    WarpSimulator per role)."""
    key = (spec.name, worlds, steps, seed)
    if key not in _MEASURED:
        _MEASURED[key] = _measure_contacts(spec, worlds, steps, seed)
    return dict(_MEASURED[key])


def _measure_contacts(spec: SourceSpec, worlds: int, steps: int, seed: int) -> dict:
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
    reset_draw: "counter" (default; one device kernel for all worlds) or "pcg64" (the CPU
    backend's per-world draws, for parity tests); see the module docstring.
    warmup: run one 1-world env step at construction, so that warp's modules are loaded
    (and compiled, the first time on a machine) before the first job rather than during it
    (None: on CUDA devices only; it takes ~1 s there, one env step on the CPU device).
    The closed-loop API (`reset`, `step`, `final_obs`) is CpuSimulator's.
    """

    def __init__(self, source: str | SourceSpec, device: str | None = None, *,
                 task: str | None = None, role: str = "source",
                 max_episode_steps: int = MAX_EPISODE_STEPS, nconmax: int | None = None,
                 njmax: int | None = None, contact_margin: float = 1.5,
                 graph: bool | None = None, quiet: bool = True, reset_draw: str = "counter",
                 warmup: bool | None = None):
        if reset_draw not in ("counter", "pcg64"):
            raise ValueError(f"reset_draw must be 'counter' or 'pcg64', got {reset_draw!r}")
        self.reset_draw = reset_draw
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
        if self.device.is_cuda if warmup is None else warmup:
            for _ in self.iter_open_loop(np.zeros((1, self.act_dim)), np.zeros((1, 1), np.uint64), 2):
                pass
            self.iteration_limit_hits = 0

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
        self._graph_open = [None, None]
        self._graph_closed = None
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
            width = self._layout_obs["width"]
            # two of each: env step t+1 runs on the GPU while the host reads env step t
            self._out_obs_pair = [wp.empty((n, width), dtype=wp.float32) for _ in range(2)]
            self._host_obs_pair = [wp.empty((n, width), dtype=wp.float32, device="cpu",
                                            pinned=pinned) for _ in range(2)]
            self._events = [wp.Event(self.device) for _ in range(2)] if self.device.is_cuda else None
            self._out_obs, self._host_obs = self._out_obs_pair[0], self._host_obs_pair[0]
            self._init_qpos_dev = wp.array(self.init_qpos, dtype=wp.float64)
            self._init_qvel_dev = wp.array(self.init_qvel, dtype=wp.float64)
            self._words_cap = 0
            self._out_closed = wp.empty((n, self._layout_closed["width"]), dtype=wp.float32)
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

    def _open_body(self, buf: int = 0) -> None:
        wp.launch(_set_ctrl_row, dim=(self._n, self.model.nu),
                  inputs=[self._actions, self._t], outputs=[self.d.ctrl])
        self._physics()
        self._launch_gather(self._layout_obs, self._out_obs_pair[buf])
        wp.launch(_advance, dim=1, inputs=[self._t])

    def _closed_body(self) -> None:
        self._physics()
        self._launch_gather(self._layout_closed, self._out_closed)

    def _run(self, which: str, buf: int = 0) -> None:
        """One env step: open loop into output buffer `buf` (0/1), or closed loop."""
        if which == "open":
            def body():
                self._open_body(buf)
        else:
            body = self._closed_body
        if not self.use_graph:
            body()
            return
        g = self._graph_open[buf] if which == "open" else self._graph_closed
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
            if which == "open":
                self._graph_open[buf] = g
            else:
                self._graph_closed = g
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
    def initial_qpos_qvel(self, seeds) -> tuple[np.ndarray, np.ndarray]:
        """(n, nq), (n, nv) float64 initial states of these seed tuples (host draw):
        "pcg64": CpuSimulator.initial_qpos_qvel's, same numbers; "counter": `counter_draw`
        (what the device kernel draws, see its docstring)."""
        if self.reset_draw == "counter":
            words, lens = counter_words(seeds)
            return counter_draw(self.spec, words, lens, self.init_qpos, self.init_qvel)
        seeds = check_seeds(seeds)
        qpos = np.empty((len(seeds), self.model.nq))
        qvel = np.empty((len(seeds), self.model.nv))
        for i, s in enumerate(seeds):
            qpos[i], qvel[i] = self.spec.draw_initial(seed_rng(s), self.init_qpos, self.init_qvel)
        return qpos, qvel

    def _draw_on_device(self, words: np.ndarray, lens: np.ndarray) -> None:
        """reset_data + the counter draw of every world's qpos/qvel (and zero cfrc_ext),
        all on the device: one upload of the seed words, no per-world host work."""
        n, width = words.shape
        with wp.ScopedDevice(self.device):
            if self._words_cap < width:
                pinned = self.device.is_cuda
                self._words_stage = wp.empty((n, width), dtype=wp.uint64, device="cpu", pinned=pinned)
                self._lens_stage = wp.empty(n, dtype=wp.int32, device="cpu", pinned=pinned)
                self._words = wp.empty((n, width), dtype=wp.uint64)
                self._lens = wp.empty(n, dtype=wp.int32)
                self._words_cap = width
            ws = self._words_stage.numpy()
            ws[:, :width] = words
            self._lens_stage.numpy()[:] = lens
            wp.copy(self._words, self._words_stage)
            wp.copy(self._lens, self._lens_stage)
            mjw.reset_data(self.wm, self.d)
            wp.launch(_draw_reset, dim=n,
                      inputs=[self._words, self._lens, self._lens, 0, self._init_qpos_dev,
                              self._init_qvel_dev, float(self.spec.noise_scale),
                              int(self.spec.qvel_noise != "uniform"), self.model.nbody],
                      outputs=[self.d.qpos, self.d.qvel, self.d.cfrc_ext])

    def _zero_cfrc(self, lead: tuple[int, ...]) -> np.ndarray | None:
        return np.zeros((*lead, self.model.nbody, 6)) if self.spec.needs_cfrc else None

    # -- open loop -----------------------------------------------------------------------
    def _open_args(self, actions, seeds, horizon):
        """_check_open_loop_args, but seeds may be an (n, L) int array (checked vectorised)."""
        if isinstance(seeds, np.ndarray):
            a, _, horizon = self._check_open_loop_args(actions, [], horizon)
            return a, seeds, horizon
        return self._check_open_loop_args(actions, seeds, horizon)

    def iter_open_loop(self, actions: np.ndarray, seeds, horizon: int
                       ) -> Iterator[tuple[int, np.ndarray]]:
        """Yields (t, obs_t) for t = 0..horizon-1, obs_t (n, obs_dim), a view valid until the
        next iteration: float32 rows of a pinned host buffer ("counter" draw; "pcg64":
        obs_0 is float64, exact, from the host). `seeds`: tuples, or an (n, L) int array
        (one tuple per row; the fast form for large n). On CUDA, env step t+1 is already
        queued when obs_t is yielded. Raises WarpOverflowError on any capacity overflow,
        before the rows of the overflowed env step are yielded."""
        a, seeds, horizon = self._open_args(actions, seeds, horizon)
        counter = self.reset_draw == "counter"
        if counter:
            words, lens = counter_words(seeds)
            n = words.shape[0]
        else:
            n = len(seeds)
            qpos0, qvel0 = self.initial_qpos_qvel(seeds)
            yield 0, self.spec.observe(qpos0, qvel0, self._zero_cfrc((n,)))
            if horizon == 1:
                return
        if n == 0:
            for t in range(0 if counter else 1, horizon):
                yield t, np.zeros((0, self.obs_dim), np.float32)
            return
        self._ensure(n)
        self._seeds = None  # the closed-loop worlds are overwritten
        lay = self._layout_obs
        ov, cols = lay["overflow"], lay["obs"]
        with wp.ScopedDevice(self.device):
            steps = a.shape[0]
            if self._actions.shape[0] < max(steps, 1):
                self._actions = wp.zeros((max(steps, 2 * self._actions.shape[0]), self.model.nu),
                                         dtype=wp.float32)
                self._graph_open = [None, None]  # the graphs hold the old buffer's address
            if steps:
                a32 = np.zeros((self._actions.shape[0], self.model.nu), np.float32)
                a32[:steps] = a
                self._actions.assign(a32)
            if counter:
                self._draw_on_device(words, lens)
            else:
                self._upload_states(qpos0, qvel0, None)
            self._t.zero_()
            cuda = self.device.is_cuda

            def launch(t: int) -> None:
                buf = t & 1
                if t == 0:  # obs_0 of the counter draw: the gather of the reset state
                    self._launch_gather(lay, self._out_obs_pair[0])
                else:
                    self._run("open", buf)
                wp.copy(self._host_obs_pair[buf], self._out_obs_pair[buf])
                if cuda:
                    wp.record_event(self._events[buf])

            def collect(t: int) -> np.ndarray:
                buf = t & 1
                if cuda:
                    wp.synchronize_event(self._events[buf])
                host = self._host_obs_pair[buf].numpy()
                self._check_overflow(host[:, ov], f"open loop, env step {t}")
                return host[:, cols]

            first = 0 if counter else 1
            launch(first)
            for t in range(first, horizon):
                if t + 1 < horizon:
                    launch(t + 1)  # queued behind env step t (other buffer): the GPU keeps working
                yield t, collect(t)

    def open_loop(self, actions: np.ndarray, seeds, horizon: int) -> np.ndarray:
        a, seeds, horizon = self._open_args(actions, seeds, horizon)
        n = seeds.shape[0] if isinstance(seeds, np.ndarray) else len(seeds)
        out = np.empty((horizon, n, self.obs_dim))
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
            self._episode[done] += 1
            self._elapsed[done] = 0
            mask[done] = 1
            again = [autoreset_seed(self._seeds[i], int(self._episode[i])) for i in done]
            qn[done], vn[done] = self.initial_qpos_qvel(again)
            self._upload_states(qn, vn, mask)
            obs[done] = spec.observe(qn[done], vn[done], self._zero_cfrc((done.size,)))
            self._track_prev[done] = self._track_of(qn[done])
        return obs, np.asarray(reward, np.float64), terminated, truncated

    def close(self) -> None:
        self._graph_open = [None, None]
        self._graph_closed = None
        self.d = None
        self._n = -1
