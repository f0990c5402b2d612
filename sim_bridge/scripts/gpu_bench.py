"""Simulator-alone throughput of the warp backend on a GPU, and the CPU backend as baseline,
measured in the same run (one device call). Prints a table and writes JSON.

    PYTHONPATH=sim_bridge python sim_bridge/scripts/gpu_bench.py --out $OUT/gpu_bench.json

Measured per model (default halfcheetah, ant) and nworld (default 1024 4096 8192 16384
32768), open loop, one uniform-random action sequence for all worlds, seeded reset states:

* warp_physics: the captured env-step graph alone (set ctrl + frame_skip mj steps +
  rne_postconstraint for Ant + the observation gather kernel), launched back to back,
  one synchronisation at the end: the device's ceiling.
* warp_sim: `WarpSimulator.iter_open_loop`, i.e. what a publisher gets: the same graph plus
  one device->host copy of the (nworld, obs_dim + 1) float32 observation rows per env step
  (synchronised), the overflow check on the host.
* cpu_rollout: `mujoco.rollout` with --cpu-threads threads (nbatch --cpu-worlds), the
  CPU backend's own engine (for Ant without cfrc_ext, which the CPU backend's per-world
  path adds within ~5 %), and cpu_sim: `CpuSimulator.open_loop` itself, same threads.

Each measurement: a warm-up (compile, graph capture), then a timed run sized to take
~--seconds seconds. Env steps/s = nworld * timed env steps / wall time. Everything is
wrapped so one failure (e.g. a contact overflow, reported) does not lose the other numbers;
the JSON is rewritten after every measurement.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
import traceback
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mujoco  # noqa: E402
from mujoco import rollout as mj_rollout  # noqa: E402

from lumos_bridge.backend_cpu import CTRL_SPEC, CpuSimulator  # noqa: E402


def log(*a):
    print(*a, flush=True)


def gpu_name() -> str:
    try:
        return subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total,driver_version",
                               "--format=csv,noheader"], capture_output=True, text=True,
                              timeout=20).stdout.strip()
    except Exception as e:  # noqa: BLE001
        return f"unknown ({e})"


def timed_steps(rate_guess: float, n: int, seconds: float, lo: int = 10, hi: int = 400) -> int:
    return int(max(lo, min(hi, seconds * rate_guess / max(n, 1))))


def bench_warp(source: str, n: int, seconds: float, device: str) -> dict:
    import warp as wp

    from lumos_bridge.backend_warp import WarpSimulator

    t0 = time.perf_counter()
    sim = WarpSimulator(source, device=device)
    t_init = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    seeds = [(1, i) for i in range(n)]
    # warm-up: compiles, captures the graph, allocates
    t0 = time.perf_counter()
    warm = rng.uniform(sim.act_low, sim.act_high, (10, sim.act_dim))
    for _ in sim.iter_open_loop(warm, seeds, 11):
        pass
    t_warm = time.perf_counter() - t0
    # rate guess from the warm-up's last steps
    t0 = time.perf_counter()
    for _ in sim.iter_open_loop(warm, seeds, 11):
        pass
    guess = n * 10 / (time.perf_counter() - t0)
    h = timed_steps(guess, n, seconds)
    acts = rng.uniform(sim.act_low, sim.act_high, (h, sim.act_dim))
    t0 = time.perf_counter()
    last = None
    for t, obs in sim.iter_open_loop(acts, seeds, h + 1):
        last = obs
    t_sim = time.perf_counter() - t0  # includes the host draw of n reset states
    finite = bool(np.isfinite(last).all())
    # physics only: the same graph, no per-step copy / sync
    with wp.ScopedDevice(sim.device):
        sim._upload_states(*sim.initial_qpos_qvel(seeds), None)
        sim._t.zero_()
        wp.synchronize_device(sim.device)
        t0 = time.perf_counter()
        for _ in range(h):
            sim._run("open")
        wp.synchronize_device(sim.device)
        t_phys = time.perf_counter() - t0
        host = sim._download(sim._out_obs, sim._host_obs)
    sim._check_overflow(host[:, sim._layout_obs["overflow"]], "physics-only run")
    t0 = time.perf_counter()
    sim.initial_qpos_qvel(seeds)
    t_draw = time.perf_counter() - t0
    res = {"backend": "warp", "source": source, "nworld": n, "env_steps": h,
           "init_s": t_init, "warmup_s": t_warm, "graph": sim.use_graph,
           "nconmax": sim.nconmax, "njmax": sim.njmax, "contact_sizing": sim.contact_sizing,
           "warp_physics_steps_per_s": n * h / t_phys,
           "warp_sim_steps_per_s": n * h / t_sim,
           "warp_sim_excl_reset_draw_steps_per_s": n * h / max(t_sim - t_draw, 1e-9),
           "host_reset_draw_s": t_draw, "obs_finite": finite,
           "iteration_limit_hits": sim.iteration_limit_hits}
    sim.close()
    return res


def check_parity(source: str, device: str, n: int = 64, steps: int = 3) -> dict:
    """max |warp - cpu| per env step on the GPU (same seeds and actions), for the record."""
    from lumos_bridge.backend_warp import WarpSimulator

    w = WarpSimulator(source, device=device)
    c = CpuSimulator(source, 1)
    seeds = [(3, i) for i in range(n)]
    acts = np.random.default_rng(1).uniform(c.act_low, c.act_high, (steps, c.act_dim))
    err = np.abs(w.open_loop(acts, seeds, steps + 1) - c.open_loop(acts, seeds, steps + 1))
    w.close()
    c.close()
    return {"check": "parity", "source": source, "device": device, "nworld": n,
            "max_abs_err_per_step": err.max(axis=(1, 2)).tolist()}


def check_closed_loop(source: str, device: str, n: int = 256, steps: int = 1005) -> dict:
    """Closed loop on the device: first steps against the CPU backend, then `steps` env steps
    (past the 1000-step truncation, so every world auto-resets once) with random actions."""
    from lumos_bridge.backend_warp import WarpSimulator

    w = WarpSimulator(source, device=device)
    c = CpuSimulator(source, 1)
    seeds = [(5, i) for i in range(n)]
    rng = np.random.default_rng(2)
    obs_err = [float(np.abs(w.reset(seeds) - c.reset(seeds)).max())]
    rew_err = []
    for _ in range(2):
        a = rng.uniform(c.act_low, c.act_high, (n, c.act_dim))
        ow, rw, _, _ = w.step(a)
        oc, rc, _, _ = c.step(a)
        obs_err.append(float(np.abs(ow - oc).max()))
        rew_err.append(float(np.abs(rw - rc).max()))
    c.close()
    w.reset(seeds)
    done = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        o, r, term, trunc = w.step(rng.uniform(c.act_low, c.act_high, (n, c.act_dim)))
        done += int(np.count_nonzero(term | trunc))
    dt = time.perf_counter() - t0
    res = {"check": "closed_loop", "source": source, "device": device, "nworld": n,
           "obs_max_abs_err_first_steps": obs_err, "reward_max_abs_err_first_steps": rew_err,
           "steps": steps, "episodes_done": done, "obs_finite": bool(np.isfinite(o).all()),
           "closed_loop_steps_per_s": n * steps / dt}
    w.close()
    return res


def bench_cpu(source: str, n: int, threads: int, seconds: float) -> dict:
    sim = CpuSimulator(source, threads)
    m, fs = sim.model, sim.frame_skip
    rng = np.random.default_rng(0)
    seeds = [(1, i) for i in range(n)]
    s0 = sim.initial_states(seeds)
    datas = [mujoco.MjData(m) for _ in range(threads)]

    def raw(h):
        acts = rng.uniform(sim.act_low, sim.act_high, (h, sim.act_dim))
        ctrl = np.ascontiguousarray(np.broadcast_to(np.repeat(acts, fs, 0), (n, h * fs, m.nu)))
        state = np.empty((n, h * fs, sim.nstate))
        t0 = time.perf_counter()
        r.rollout([m] * n, datas, s0, ctrl, control_spec=CTRL_SPEC, skip_checks=True,
                  nstep=h * fs, state=state)
        return time.perf_counter() - t0

    with mj_rollout.Rollout(nthread=threads) as r:
        guess = n * 5 / raw(5)
        h = timed_steps(guess, n, seconds, lo=5, hi=1000)
        t_raw = min(raw(h), raw(h))
    acts = rng.uniform(sim.act_low, sim.act_high, (h, sim.act_dim))
    t0 = time.perf_counter()
    sim.open_loop(acts, seeds, h + 1)
    t_sim = time.perf_counter() - t0
    sim.close()
    return {"backend": "cpu", "source": source, "nworld": n, "threads": threads, "env_steps": h,
            "cpu_rollout_steps_per_s": n * h / t_raw, "cpu_sim_steps_per_s": n * h / t_sim}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sources", nargs="+", default=["halfcheetah", "ant"])
    p.add_argument("--nworld", nargs="+", type=int, default=[1024, 4096, 8192, 16384, 32768])
    p.add_argument("--device", default="cuda")
    p.add_argument("--cpu-threads", type=int, default=os.cpu_count() or 1)
    p.add_argument("--cpu-worlds", type=int, default=1024)
    p.add_argument("--seconds", type=float, default=2.0, help="target length of a timed run")
    p.add_argument("--skip-cpu", action="store_true")
    p.add_argument("--closed-loop", action="store_true",
                   help="only the closed-loop check (reset/step with auto-reset) per source")
    p.add_argument("--out", default="gpu_bench.json")
    ns = p.parse_args(argv)
    import warp as wp

    report = {"date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "host": platform.node(),
              "cpu_count": os.cpu_count(), "gpu": gpu_name(), "python": platform.python_version(),
              "mujoco": mujoco.__version__, "warp": wp.__version__,
              "command": " ".join(sys.argv), "results": [], "errors": []}
    try:
        import mujoco_warp
        report["mujoco_warp"] = mujoco_warp.__version__
    except Exception:  # noqa: BLE001
        pass
    out = Path(ns.out)

    def save():
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=1, default=str) + "\n")

    log(f"# {report['gpu']} | {report['cpu_count']} CPUs | mujoco {report['mujoco']} "
        f"warp {report['warp']}")
    for src in ns.sources if ns.closed_loop else []:
        try:
            r = check_closed_loop(src, ns.device)
            report["results"].append(r)
            log(f"{src:12s} closed loop on {ns.device}: {r}")
        except Exception as e:  # noqa: BLE001
            report["errors"].append({"source": src, "check": "closed_loop", "error": repr(e),
                                     "trace": traceback.format_exc()})
            log(f"{src} closed loop FAILED: {e!r}")
        save()
    for src in ns.sources if not ns.closed_loop else []:
        if not ns.skip_cpu:
            try:
                r = bench_cpu(src, ns.cpu_worlds, ns.cpu_threads, ns.seconds)
                report["results"].append(r)
                log(f"{src:12s} cpu  {ns.cpu_worlds:6d} worlds {ns.cpu_threads} threads: "
                    f"rollout {r['cpu_rollout_steps_per_s']:12,.0f}  CpuSimulator "
                    f"{r['cpu_sim_steps_per_s']:12,.0f} env-steps/s")
            except Exception as e:  # noqa: BLE001
                report["errors"].append({"source": src, "backend": "cpu", "error": repr(e),
                                         "trace": traceback.format_exc()})
                log(f"{src} cpu FAILED: {e!r}")
            save()
        try:
            r = check_parity(src, ns.device)
            report["results"].append(r)
            log(f"{src:12s} parity on {ns.device}: max |warp - cpu| per env step "
                f"{np.array2string(np.array(r['max_abs_err_per_step']), precision=2)}")
        except Exception as e:  # noqa: BLE001
            report["errors"].append({"source": src, "check": "parity", "error": repr(e),
                                     "trace": traceback.format_exc()})
            log(f"{src} parity FAILED: {e!r}")
        save()
        for n in ns.nworld:
            try:
                r = bench_warp(src, n, ns.seconds, ns.device)
                report["results"].append(r)
                log(f"{src:12s} warp {n:6d} worlds: physics {r['warp_physics_steps_per_s']:12,.0f}"
                    f"  sim (1 copy/step) {r['warp_sim_steps_per_s']:12,.0f} env-steps/s  "
                    f"[{r['env_steps']} steps, warm-up {r['warmup_s']:.1f}s, nconmax "
                    f"{r['nconmax']} njmax {r['njmax']}]")
            except Exception as e:  # noqa: BLE001
                report["errors"].append({"source": src, "backend": "warp", "nworld": n,
                                         "error": repr(e), "trace": traceback.format_exc()})
                log(f"{src} warp {n} FAILED: {e!r}")
            save()
    save()
    log(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
