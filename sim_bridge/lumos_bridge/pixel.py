"""PixelCartPole: InvertedPendulum-v5 seen through MuJoCo's offscreen renderer on the CPU.

The target observation of `pixelcartpole` is the difference of two consecutive grayscale
frames of a 40 x 60 (H x W) view centred on the cart, flattened row-major to 2400 floats
(row 0 is the top row of the image). Its source, `invertedpendulum-masked`, observes only
(pole angle, pole angular velocity); the physics is InvertedPendulum-v5's, reproduced
exactly by the CPU backend.

The image (all of it is stored in the task file's `params.render`, and read from there)
----------------------------------------------------------------------------------------
* Camera: a free camera looking along +y (azimuth 90, elevation 0, fovy 45 from the model),
  `lookat` = the cart body's position (cart x, 0, 0) of the frame's own state, distance 1.6
  so the 0.65 m pole fits the upper half. Rendering straight at 40 x 60 with the camera on
  the cart IS the crop centred on the cart: no larger image is rendered and cut.
  Consequence (as in the paper): the cart never moves in the image, only the pole (and the
  far end of the rail when the cart nears it), so the cart's position and velocity are
  essentially unobservable, which is why the source masks them.
* Lighting: the model has no light; the headlight is set to ambient 0.4, diffuse 0.6 (the
  default 0.1 / 0.4 leaves the pole at ~20 % gray). Shadow, reflection and skybox passes
  are off (the model has no light that casts shadows, no floor, no skybox: they cost
  render time and draw nothing). Anti-aliasing: MuJoCo's default 4x MSAA offscreen
  buffer, kept because the pole moves less than a pixel per step and MSAA turns that into
  a graded change of edge pixels instead of an occasional one-pixel jump.
* Supersampling (`supersample` k, default 1): render at (40 k) x (60 k) and average k x k
  blocks (exact integer sums). llvmpipe clamps MSAA to 4 samples (8 and 16 give the same
  frames), so this is the only way to more coverage samples per pixel; k = 2 costs ~3x
  render time and did not clearly help a supervised map, so the task uses k = 1.
* Tessellation: capsules with 12 slices and 6 stacks instead of MuJoCo's 28 / 16. Vertex
  work, not pixels, is what a 40 x 60 frame costs on llvmpipe (~3x), while the 3-pixel-wide
  pole's silhouette changes by a fraction of a pixel (mean |difference| 0.002 gray).
  Measured: sim_bridge/scripts/bench_render.py --variants, docs/TASKS.md.
* Gray = (0.299 R + 0.587 G + 0.114 B) / 255 in [0, 1], computed elementwise in float64
  (deterministic, no BLAS reduction order).

Observation convention
----------------------
obs[t] = F(s_t) - F(s_{t-1}) for t >= 1, where F is the frame of a state (each frame
centred on its own state's cart).

obs[0] (after a reset, open-loop or closed-loop) = F(s_0) - F(s~_{-1}) with
s~_{-1} = (qpos_0 - dt qvel_0), dt = 0.04 s, one env step (frame_skip 2 x 0.02 s): the
state one env step before the reset state, extrapolated back at the reset velocity.
Why: the undo map must turn obs_T[0] into obs_S[0] = (angle_0, ang. vel._0), which
varies with the reset noise; a zero obs[0] would carry no information at all and bias
every feature sum's first term, while this one is a frame difference with the same
meaning and scale as every later one. It is a function of the reset state only, so it
is deterministic per seed, and the same in open loop and closed loop (and after every
auto-reset).

Rendering is batched: one GL context, one MjrContext, one MjvScene and one scratch MjData
per simulator, reused for every world and step, frames read into a reused uint8 buffer and
converted for the whole batch at once. (Rendering many worlds as tiles of one large
buffer was measured too: it saves little on llvmpipe, and a world's pixels then depend on
its tile's position by one rasteriser snap at a few edge pixels, so obs would depend on the
batch layout; it is not used.) The GL platform is OSMesa unless MUJOCO_GL=egl; OSMesa
needs the Debian package libosmesa6 (`make setup` installs it).

Verification helpers (never for fitting): `PixelCartPoleSimulator.last_source_obs` is the
source observation of the states behind the last open_loop/reset/step, so a learned pixel
map can be checked against the true (angle, ang. vel.) of the very states it saw. There is
no closed-form undo of a frame difference (when the pole does not move the difference is
zero whatever the angle).
"""

from __future__ import annotations

import atexit
import os
import weakref
from collections.abc import Sequence

import numpy as np

from .sources import MAX_EPISODE_STEPS, Simulator, TaskError, source_spec

HEIGHT, WIDTH = 40, 60
GRAY_WEIGHTS = (0.299, 0.587, 0.114)

#: The rendering definition of the pixel task (written to the task file's params.render).
DEFAULT_RENDER = {
    "height": HEIGHT,
    "width": WIDTH,
    "layout": "row-major H x W, row 0 at the top of the image",
    "camera": {"type": "free", "lookat": "cart body position of the frame's own state",
               "distance": 1.6, "azimuth": 90.0, "elevation": 0.0},
    "headlight": {"ambient": 0.4, "diffuse": 0.6},
    "msaa_samples": 4,
    "supersample": 1,
    "quality": {"numslices": 12, "numstacks": 6},
    "flags_off": ["shadow", "reflection", "skybox"],
    "gray_weights": list(GRAY_WEIGHTS),
    "gray_scale": "gray = (w . rgb) / 255, in [0, 1]",
}


# Renderers still open at exit are closed by atexit, before module teardown: the OSMesa
# context's own __del__ raises once PyOpenGL is half torn down (FACTS.md).
_OPEN: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_open_renderers() -> None:
    for r in list(_OPEN):
        r.close()


def gl_platform() -> str:
    """The GL platform used for offscreen rendering: MUJOCO_GL if egl/osmesa, else osmesa."""
    p = os.environ.get("MUJOCO_GL", "").strip().lower()
    return p if p in ("egl", "osmesa") else "osmesa"


def _gl_context_class():
    platform = gl_platform()
    # llvmpipe's own raster threads only add synchronisation at 40 x 60 (measured 2.4x
    # slower on the loaded 2-core VM); the simulator processes are the parallelism.
    os.environ.setdefault("LP_NUM_THREADS", "0")
    try:
        if platform == "egl":
            from mujoco.egl import GLContext
        else:
            from mujoco.osmesa import GLContext
    except Exception as e:  # noqa: BLE001 - missing system library or a PyOpenGL clash
        hint = ("install the Debian package libosmesa6 (make setup does)"
                if platform == "osmesa" else "needs an EGL driver")
        raise TaskError(f"offscreen rendering ({platform}) is unavailable: "
                        f"{' '.join(str(e).split())}; {hint}") from None
    return GLContext


def check_frames(frames: np.ndarray, what: str = "frames") -> np.ndarray:
    """Validates a batch of grayscale frames (..., HEIGHT, WIDTH); TaskError otherwise."""
    f = np.asarray(frames)
    if f.ndim < 2 or f.shape[-2:] != (HEIGHT, WIDTH):
        raise TaskError(f"{what}: image of shape {f.shape[-2:] if f.ndim >= 2 else f.shape}, "
                        f"expected ({HEIGHT}, {WIDTH}) (H x W)")
    if f.dtype.kind not in "fiu":
        raise TaskError(f"{what}: dtype {f.dtype} is not numeric")
    if f.dtype.kind == "f" and not np.isfinite(f).all():
        bad = np.argwhere(~np.isfinite(f.reshape(-1, HEIGHT * WIDTH)).all(axis=1)).ravel()
        raise TaskError(f"{what}: non-finite pixels in {len(bad)} frame(s) "
                        f"(first at flat index {int(bad[0])})")
    return f


def frame_difference(current: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """The pixel observation of frames (..., H, W): (current - previous) flattened, float64."""
    cur = check_frames(current, "current frames")
    prev = check_frames(previous, "previous frames")
    if cur.shape != prev.shape:
        raise TaskError(f"frame batches differ in shape: {cur.shape} vs {prev.shape}")
    d = cur.astype(np.float64) - prev.astype(np.float64)
    return d.reshape(*d.shape[:-2], HEIGHT * WIDTH)


class PixelRenderer:
    """Batched grayscale frames of InvertedPendulum states (see the module docstring).

    render(qpos (n, nq), out (n, H, W) float64): one frame per row of qpos, all through the
    same GL context and buffers. close() frees the GL resources (explicitly: the OSMesa
    context's __del__ can fail at interpreter exit).
    """

    BLOCK = 64  # worlds per uint8 frame buffer

    def __init__(self, render: dict | None = None):
        import mujoco

        self._mj = mujoco
        r = dict(DEFAULT_RENDER if render is None else render)
        self.height, self.width = int(r["height"]), int(r["width"])
        if (self.height, self.width) != (HEIGHT, WIDTH):
            raise TaskError(f"render size {self.height}x{self.width}, expected {HEIGHT}x{WIDTH}")
        self.supersample = k = int(r.get("supersample", 1))
        if k < 1:
            raise TaskError(f"render supersample must be >= 1, got {k}")
        self._rh, self._rw = self.height * k, self.width * k  # rendered, then k x k pooled
        spec = source_spec("invertedpendulum")
        m = mujoco.MjModel.from_xml_path(spec.xml_path)
        m.vis.global_.offwidth = self._rw  # the offscreen buffer is cleared whole
        m.vis.global_.offheight = self._rh
        m.vis.quality.offsamples = int(r["msaa_samples"])
        m.vis.quality.numslices = int(r["quality"]["numslices"])
        m.vis.quality.numstacks = int(r["quality"]["numstacks"])
        m.vis.headlight.ambient[:] = float(r["headlight"]["ambient"])
        m.vis.headlight.diffuse[:] = float(r["headlight"]["diffuse"])
        self.model = m
        self._data = mujoco.MjData(m)
        self._cart = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "cart")
        self._gl = None
        self._ctx = None
        GLContext = _gl_context_class()
        try:
            self._gl = GLContext(self._rw, self._rh)
            self._gl.make_current()
            self._ctx = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)
        except Exception as e:  # noqa: BLE001 - a GL driver failure, one line
            self.close()
            raise TaskError(f"offscreen rendering ({gl_platform()}): cannot create a GL "
                            f"context: {' '.join(str(e).split())}") from None
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._scene = mujoco.MjvScene(m, maxgeom=64)
        flag = {"shadow": mujoco.mjtRndFlag.mjRND_SHADOW,
                "reflection": mujoco.mjtRndFlag.mjRND_REFLECTION,
                "skybox": mujoco.mjtRndFlag.mjRND_SKYBOX}
        for name in r["flags_off"]:
            self._scene.flags[flag[name]] = 0
        self._opt = mujoco.MjvOption()
        self._pert = mujoco.MjvPerturb()
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.distance = float(r["camera"]["distance"])
        cam.azimuth = float(r["camera"]["azimuth"])
        cam.elevation = float(r["camera"]["elevation"])
        self._cam = cam
        self._viewport = mujoco.MjrRect(0, 0, self._rw, self._rh)
        self._catmask = mujoco.mjtCatBit.mjCAT_ALL.value
        self._w = tuple(float(x) for x in r["gray_weights"])
        self._rgb = np.empty((0, self._rh, self._rw, 3), np.uint8)
        self._one = np.empty((self._rh, self._rw, 3), np.uint8)
        self.frames_rendered = 0
        _OPEN.add(self)

    def _rgb_buffer(self, n: int) -> np.ndarray:
        if self._rgb.shape[0] < n:
            self._rgb = np.empty((n, self._rh, self._rw, 3), np.uint8)
        return self._rgb[:n]

    def render(self, qpos: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Frames (n, H, W) float64 in [0, 1] of the states qpos (n, nq)."""
        if self._ctx is None:
            raise RuntimeError("PixelRenderer used after close()")
        mj, m, d = self._mj, self.model, self._data
        q = np.asarray(qpos, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != m.nq:
            raise TaskError(f"states of shape {q.shape}, expected (n, {m.nq})")
        finite = np.isfinite(q).all(axis=1)
        if not finite.all():
            i = int(np.flatnonzero(~finite)[0])
            raise TaskError(f"world {i}: non-finite state qpos {q[i].tolist()} cannot be rendered")
        n = q.shape[0]
        if out is None:
            out = np.empty((n, self.height, self.width))
        self._gl.make_current()  # another renderer in this thread may have been current
        cam, scn, vp, ctx, one = self._cam, self._scene, self._viewport, self._ctx, self._one
        h, w, k = self.height, self.width, self.supersample
        w0, w1, w2 = self._w
        for lo in range(0, n, self.BLOCK):  # blocks bound the uint8 buffer of large batches
            hi = min(n, lo + self.BLOCK)
            rgb = self._rgb_buffer(hi - lo)
            for i in range(lo, hi):
                d.qpos[:] = q[i]
                mj.mj_kinematics(m, d)
                cam.lookat[:] = d.xpos[self._cart]
                mj.mjv_updateScene(m, d, self._opt, self._pert, cam, self._catmask, scn)
                mj.mjr_render(vp, scn, ctx)
                mj.mjr_readPixels(one, None, vp, ctx)
                rgb[i - lo] = one[::-1]  # OpenGL rows start at the bottom
            # k x k pooling as exact integer sums, then the gray weights: deterministic
            c = rgb if k == 1 else rgb.reshape(hi - lo, h, k, w, k, 3).sum(axis=(2, 4),
                                                                              dtype=np.uint32)
            o = out[lo:hi]
            np.multiply(c[..., 0], w0, out=o)
            o += c[..., 1] * w1
            o += c[..., 2] * w2
            o /= 255.0 * k * k
        self.frames_rendered += n
        return out

    def close(self) -> None:
        if self._ctx is not None:
            # mjr_freeContext deletes GL objects of the CURRENT context: make it ours, or
            # closing this renderer would wreck another one's buffers
            if self._gl is not None:
                self._gl.make_current()
            self._ctx.free()
            self._ctx = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


class PixelCartPoleSimulator(Simulator):
    """The target role of `pixelcartpole` (see the module docstring).

    Physics: `CpuSimulator("invertedpendulum")`, whose full observation is the whole state
    (qpos = obs[:2], qvel = obs[2:]); the same seeds give the same trajectories as the
    source `invertedpendulum-masked` (same model, same reset draws). Rewards, termination,
    truncation and same-step auto-reset are the CPU backend's; `final_obs` holds the pixel
    observation of each done world's terminal state.
    """

    def __init__(self, nthreads: int = 1, *, task: str = "pixelcartpole",
                 render: dict | None = None, max_episode_steps: int = MAX_EPISODE_STEPS):
        from .backend_cpu import CpuSimulator

        self.base = CpuSimulator("invertedpendulum", nthreads, task=task, role="target",
                                 max_episode_steps=max_episode_steps)
        try:
            self.renderer = PixelRenderer(render)
        except BaseException:
            self.base.close()
            raise
        self.task, self.role = task, "target"
        self.source = "invertedpendulum-masked"
        self.obs_dim = HEIGHT * WIDTH
        self.act_dim = self.base.act_dim
        self.act_low, self.act_high = self.base.act_low, self.base.act_high
        self.frame_skip = self.base.frame_skip
        self.max_episode_steps = self.base.max_episode_steps
        self.dt = self.base.dt
        self._nq = self.base.model.nq
        self._prev: np.ndarray | None = None  # closed loop: each world's last frame
        self.final_obs = None
        self.last_source_obs: np.ndarray | None = None

    def _split(self, full: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return full[..., :self._nq], full[..., self._nq:]

    def _first_obs(self, full: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """obs[0] of reset states `full` (n, 4) whose frames are `frames` (n, H, W)."""
        qpos, qvel = self._split(full)
        before = self.renderer.render(qpos - self.dt * qvel)
        return (frames - before).reshape(len(full), self.obs_dim)

    def open_loop(self, actions: np.ndarray, seeds: Sequence[tuple[int, ...]],
                  horizon: int) -> np.ndarray:
        full = self.base.open_loop(actions, seeds, horizon)  # (horizon, n, 4)
        h, n = full.shape[0], full.shape[1]
        out = np.empty((h, n, self.obs_dim))
        self.last_source_obs = full[..., [1, 3]].copy()
        if n == 0:
            return out
        ring = np.empty((2, n, HEIGHT, WIDTH))
        qpos, _ = self._split(full)
        self.renderer.render(qpos[0], out=ring[0])
        out[0] = self._first_obs(full[0], ring[0])
        for t in range(1, h):
            cur, prev = ring[t % 2], ring[(t - 1) % 2]
            self.renderer.render(qpos[t], out=cur)
            np.subtract(cur, prev, out=out[t].reshape(n, HEIGHT, WIDTH))
        return out

    def reset(self, seeds: Sequence[tuple[int, ...]]) -> np.ndarray:
        full = self.base.reset(seeds)
        frames = self.renderer.render(self._split(full)[0])
        self._prev = frames
        self.final_obs = None
        self.last_source_obs = full[:, [1, 3]].copy()
        return self._first_obs(full, frames)

    def step(self, actions: np.ndarray):
        if self._prev is None:
            raise RuntimeError("step() before reset()")
        full, reward, terminated, truncated = self.base.step(actions)
        # base.final_obs rows are every world's post-step state (before any auto-reset)
        n = full.shape[0]
        frames = self.renderer.render(self._split(self.base.final_obs)[0])
        self.final_obs = (frames - self._prev).reshape(n, self.obs_dim)
        obs = self.final_obs.copy()
        done = np.flatnonzero(terminated | truncated)
        if done.size:
            fresh = full[done]
            f0 = self.renderer.render(self._split(fresh)[0])
            obs[done] = self._first_obs(fresh, f0)
            frames[done] = f0
        self._prev = frames
        self.last_source_obs = full[:, [1, 3]].copy()
        return obs, reward, terminated, truncated

    def close(self) -> None:
        self.base.close()
        self.renderer.close()
