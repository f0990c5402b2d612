"""PixelCartPole rendering throughput: lumos' batched renderer against mujoco.Renderer loops.

All in one process and one run, interleaved repeat by repeat, medians over `--repeats`:

- renderer_loop: the loop a researcher would write with `mujoco.Renderer(model, 40, 60)`
                 on the task's model settings (same tessellation, headlight, MSAA, flags
                 off): per state mj_forward, camera on the cart, update_scene, render()
                 (a new array each frame), numpy gray. Its frames are checked equal to
                 lumos' (so the ratio is about the loop, not about the picture).
                 With the task's k x k supersampling it renders at (40 k) x (60 k) and
                 averages k x k blocks in numpy.
- stock_loop:    the same loop at 40 x 60 on the unmodified Gymnasium model with mujoco.Renderer's
                 defaults (28x16 capsule tessellation, shadow/reflection/skybox passes on):
                 the out-of-the-box cost of a 40x60 frame.
- batched:       `lumos_bridge.pixel.PixelRenderer.render` of the whole batch (one GL
                 context, scene and buffers reused, kinematics only, batch gray conversion).
- variants:      (--variants) the batched renderer with one task setting changed: stock
                 28x16 tessellation, MSAA off, 2x2 supersampling (what each choice costs).
- open_loop:     `PixelCartPoleSimulator.open_loop` (physics + horizon + 1 frames per
                 rollout): target observations per second as the calibration sees them.

Frames are of random states (cart x in [-0.8, 0.8], pole angle in [-0.2, 0.2]).

    python sim_bridge/scripts/bench_render.py --worlds 256 --repeats 5 --variants
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

# before mujoco is imported: mujoco.Renderer picks its GL platform at import time
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("LP_NUM_THREADS", "0")  # as lumos_bridge.pixel sets it

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "sim_bridge"))


@dataclasses.dataclass
class Args:
    worlds: int = 256      # frames per batch
    repeats: int = 5
    horizon: int = 6       # open_loop rollout length (the paper's pixel sequences: 5 actions)
    variants: bool = False  # also time the batched renderer with other task settings
    out: str = ""          # write JSON results here


#: the task's render settings changed one at a time (what each choice costs or saves)
VARIANTS = {
    "tessellation_28x16": {"quality": {"numslices": 28, "numstacks": 16}},
    "msaa_off": {"msaa_samples": 0},
    "supersample_2": {"supersample": 2},
}


def parse_args(argv=None) -> Args:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in dataclasses.fields(Args):
        if isinstance(f.default, bool):
            p.add_argument(f"--{f.name.replace('_', '-')}", action="store_true")
        else:
            p.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default)
    return Args(**vars(p.parse_args(argv)))


def renderer_loop(renderer, model, data, cam, qpos, weights, k=1):
    import mujoco

    frames = []
    for q in qpos:
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        cam.lookat[:] = data.xpos[1]
        renderer.update_scene(data, camera=cam)
        rgb = renderer.render().astype(np.float64)
        if k > 1:  # the task's k x k supersampling: block means
            rgb = rgb.reshape(rgb.shape[0] // k, k, rgb.shape[1] // k, k, 3).mean(axis=(1, 3))
        frames.append((rgb[..., 0] * weights[0] + rgb[..., 1] * weights[1]
                       + rgb[..., 2] * weights[2]) / 255.0)
    return np.stack(frames)


def make_renderer(stock: bool, render: dict):
    import mujoco

    from lumos_bridge.sources import gym_asset

    m = mujoco.MjModel.from_xml_path(gym_asset("inverted_pendulum.xml"))
    if not stock:
        m.vis.quality.offsamples = render["msaa_samples"]
        m.vis.quality.numslices = render["quality"]["numslices"]
        m.vis.quality.numstacks = render["quality"]["numstacks"]
        m.vis.headlight.ambient[:] = render["headlight"]["ambient"]
        m.vis.headlight.diffuse[:] = render["headlight"]["diffuse"]
    k = 1 if stock else render.get("supersample", 1)
    r = mujoco.Renderer(m, height=render["height"] * k, width=render["width"] * k)
    if not stock:
        for f in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                  mujoco.mjtRndFlag.mjRND_SKYBOX):
            r.scene.flags[f] = 0
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.distance = render["camera"]["distance"]
    cam.azimuth = render["camera"]["azimuth"]
    cam.elevation = render["camera"]["elevation"]
    return r, m, mujoco.MjData(m), cam, k


def run_loop(parts, qpos, w):
    r, m, d, cam, k = parts
    return renderer_loop(r, m, d, cam, qpos, w, k)


def main(argv=None) -> dict:
    a = parse_args(argv)
    from lumos_bridge import pixel
    from lumos_bridge.tasks import make_simulator, task_info

    render = task_info("pixelcartpole")["params"]["render"]
    w = render["gray_weights"]
    rng = np.random.default_rng(0)
    qpos = np.stack([rng.uniform(-0.8, 0.8, a.worlds), rng.uniform(-0.2, 0.2, a.worlds)], 1)
    ours = pixel.PixelRenderer(render)
    variants = {}
    for name, change in (VARIANTS.items() if a.variants else ()):
        v = json.loads(json.dumps(render))
        for key, val in change.items():
            v[key] = {**v[key], **val} if isinstance(val, dict) else val
        variants[name] = pixel.PixelRenderer(v)
    loops = {"renderer_loop": make_renderer(False, render), "stock_loop": make_renderer(True, render)}
    sim = make_simulator("pixelcartpole", "target", 1)
    acts = rng.uniform(-3, 3, (a.horizon - 1, 1))
    seeds = [(0, i) for i in range(a.worlds)]
    # warm-up (shader compilation, buffers) and the same-picture check
    same = ours.render(qpos)
    loop_frames = run_loop(loops["renderer_loop"], qpos, w)
    # the pixels are the same; the gray sums round differently (a few 1e-16)
    max_diff = float(np.abs(same - loop_frames).max())
    identical = max_diff < 1e-12
    run_loop(loops["stock_loop"], qpos[:8], w)
    # how much each variant changes the picture: mean |gray difference| per pixel
    picture_change = {k: float(np.abs(r.render(qpos) - same).mean()) for k, r in variants.items()}
    sim.open_loop(acts, seeds[:8], a.horizon)
    times: dict[str, list[float]] = {k: [] for k in ("batched", "renderer_loop", "stock_loop",
                                                     "open_loop", *variants)}
    for rep in range(a.repeats):
        t = time.perf_counter()
        ours.render(qpos)
        times["batched"].append(time.perf_counter() - t)
        for name, parts in loops.items():
            t = time.perf_counter()
            run_loop(parts, qpos, w)
            times[name].append(time.perf_counter() - t)
        t = time.perf_counter()
        sim.open_loop(acts, seeds, a.horizon)
        times["open_loop"].append(time.perf_counter() - t)
        for name, r in variants.items():
            t = time.perf_counter()
            r.render(qpos)
            times[name].append(time.perf_counter() - t)
        print(f"repeat {rep + 1}/{a.repeats}: batched {a.worlds / times['batched'][-1]:.0f} "
              f"frames/s, renderer loop {a.worlds / times['renderer_loop'][-1]:.0f}, stock "
              f"{a.worlds / times['stock_loop'][-1]:.0f}", file=sys.stderr, flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    res = {
        "machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cpus",
        "gl": f"{pixel.gl_platform()} LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS')}",
        "supersample": render.get("supersample", 1), "msaa_samples": render["msaa_samples"],
        "worlds": a.worlds, "repeats": a.repeats, "horizon": a.horizon,
        "frames_identical_to_renderer_loop": identical, "max_abs_diff": max_diff,
        "batched_frames_per_s": a.worlds / med["batched"],
        "renderer_loop_frames_per_s": a.worlds / med["renderer_loop"],
        "stock_loop_frames_per_s": a.worlds / med["stock_loop"],
        "open_loop_obs_per_s": a.worlds * a.horizon / med["open_loop"],
        "open_loop_frames_per_s": a.worlds * (a.horizon + 1) / med["open_loop"],
        "load_average": os.getloadavg(),
    }
    res["variants_frames_per_s"] = {k: a.worlds / med[k] for k in variants}
    res["variants_mean_abs_gray_change"] = picture_change
    res["ratio_vs_renderer_loop"] = med["renderer_loop"] / med["batched"]
    res["ratio_vs_stock_loop"] = med["stock_loop"] / med["batched"]
    for name, (r, *_rest) in loops.items():
        r.close()
    ours.close()
    for r in variants.values():
        r.close()
    sim.close()
    print(f"pixelcartpole rendering, {a.worlds} frames per batch, medians of {a.repeats}:")
    print(f"  batched (lumos)        {res['batched_frames_per_s']:8.0f} frames/s")
    print(f"  mujoco.Renderer loop   {res['renderer_loop_frames_per_s']:8.0f} frames/s   "
          f"lumos {res['ratio_vs_renderer_loop']:.2f}x (same frames: {identical})")
    print(f"  stock Renderer loop    {res['stock_loop_frames_per_s']:8.0f} frames/s   "
          f"lumos {res['ratio_vs_stock_loop']:.2f}x")
    print(f"  open_loop (physics + render) {res['open_loop_obs_per_s']:8.0f} target obs/s "
          f"({res['open_loop_frames_per_s']:.0f} frames/s)")
    for k, v in res["variants_frames_per_s"].items():
        print(f"  batched, {k:22s} {v:8.0f} frames/s   ({v / res['batched_frames_per_s']:.2f}x "
              f"the task's settings; mean |gray change| {picture_change[k]:.4f})")
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=2) + "\n")
    return res


if __name__ == "__main__":
    main()
