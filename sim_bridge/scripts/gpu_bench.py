"""Warp backend throughput on a GPU: the simulator alone, end to end through the Rust runtime
(`lumos calibrate --backend warp`), and the CPU backend as baseline, all measured in the same
run (one device call). Prints a table and writes JSON.

    PYTHONPATH=sim_bridge python sim_bridge/scripts/gpu_bench.py --out $OUT/gpu_bench.json
    # end to end (needs the lumos binary and iceoryx2):
    LUMOS_BIN=target/release/lumos PYTHONPATH=sim_bridge python sim_bridge/scripts/gpu_bench.py \
        --e2e --out $OUT/gpu_e2e.json

--e2e measures, per source (halfcheetah -> task rotated-halfcheetah, ant -> rotated-ant) and
nworld (= --chunk-worlds, one chunk = nworld rollouts of one GPU batch), --repeats times,
medians reported:

* sim_chunks: the simulator alone doing the calibration's work: `WarpSimulator.iter_open_loop`
  chunks of nworld rollouts and the calibration's horizon, seeds as the simulator process
  builds them (one counter-based reset draw per chunk on the device), each env step's
  float32 rows copied once into a host buffer (what the publisher copies into shared
  memory). Warm (graphs captured), timed over ~--seconds.
* e2e: `lumos calibrate --task T --backend warp --sims 1 --chunk-worlds nworld --json`:
  warp simulator process -> iceoryx2 -> Rust accumulators -> LUMOS-LIN fit; the runtime's
  own env_steps_per_s (source + target samples accumulated / sampling seconds, which include
  the first chunk's device allocation and graph capture). ratio = e2e / sim_chunks.
* cpu_e2e: the same calibration on the CPU backend, --cpu-sims simulator processes of
  --cpu-threads-per-sim MuJoCo threads (16 cores: 16 x 1), default chunks.
Horizons (flags): HalfCheetah 15 steps x 2 sequences (30 equations for 18 unknowns per row),
Ant 8 x 14 (112 for 106): short horizons keep one repeat within --e2e-seconds.

Measured per model (default halfcheetah, ant) and nworld (default 1024 4096 8192 16384
32768), open loop, one uniform-random action sequence for all worlds, seeded reset states:

* warp_physics: the captured env-step graph alone (set ctrl + frame_skip mj steps +
  rne_postconstraint for Ant + the observation gather kernel), launched back to back,
  one synchronisation at the end: the device's ceiling.
* warp_sim: `WarpSimulator.iter_open_loop`, i.e. what a publisher gets: the device reset
  draw, the same graph plus one device->host copy of the (nworld, obs_dim + 1) float32
  observation rows per env step (double-buffered), the overflow check on the host.
  reset_draw_s: the device reset draw alone (reset_data + the counter kernel).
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

#: end-to-end presets per source: (task, horizon, sequences, obs dim)
E2E_TASKS = {"halfcheetah": ("rotated-halfcheetah", 15, 2, 17), "ant": ("rotated-ant", 8, 14, 105),
             "swimmer": ("rotated-swimmer", 9, 1, 8)}


def runtime_chunk_cap(horizon: int, dim: int) -> int:
    """The largest warp chunk `lumos calibrate` accepts (runtime/service/src/sampler.rs
    `default_chunk_worlds`): one env step of a chunk within one MAX_BATCH_ELEMS sample; the
    streamed warp path has no per-chunk memory cap (`horizon` is kept for the message)."""
    from lumos_bridge import wire

    del horizon
    return wire.MAX_BATCH_ELEMS // dim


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
    seeds = chunk_seeds(1, 0, 0, 0, n)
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
    from lumos_bridge.backend_warp import counter_words

    words, lens = counter_words(seeds)
    wp.synchronize_device(sim.device)
    t0 = time.perf_counter()
    sim._draw_on_device(words, lens)  # what iter_open_loop does per call
    wp.synchronize_device(sim.device)
    t_draw = time.perf_counter() - t0
    res = {"backend": "warp", "source": source, "nworld": n, "env_steps": h,
           "init_s": t_init, "warmup_s": t_warm, "graph": sim.use_graph,
           "nconmax": sim.nconmax, "njmax": sim.njmax, "contact_sizing": sim.contact_sizing,
           "warp_physics_steps_per_s": n * h / t_phys,
           "warp_sim_steps_per_s": n * h / t_sim,
           "warp_sim_excl_reset_draw_steps_per_s": n * h / max(t_sim - t_draw, 1e-9),
           "reset_draw_s": t_draw, "reset_draw": sim.reset_draw, "obs_finite": finite,
           "iteration_limit_hits": sim.iteration_limit_hits}
    sim.close()
    return res


def chunk_seeds(seed: int, role: int, job: int, begin: int, n: int) -> np.ndarray:
    """The simulator process's seed rows (seed, role, job, rollout) of one chunk."""
    s = np.empty((n, 4), np.uint64)
    s[:, 0], s[:, 1], s[:, 2] = seed, role, job
    s[:, 3] = np.arange(begin, begin + n, dtype=np.uint64)
    return s


def bench_sim_chunks(source: str, n: int, horizon: int, seconds: float, repeats: int,
                     device: str) -> dict:
    """The simulator alone doing a calibration's chunks (see the module docstring)."""
    from lumos_bridge.backend_warp import WarpSimulator

    sim = WarpSimulator(source, device=device)
    rng = np.random.default_rng(0)
    acts = rng.uniform(sim.act_low, sim.act_high, (horizon - 1, sim.act_dim))
    sink = np.empty((n, sim.obs_dim), np.float32)
    chunk = [0]

    def one_chunk():
        for _, rows in sim.iter_open_loop(acts, chunk_seeds(1, chunk[0] & 1, 0, n * chunk[0], n),
                                          horizon):
            np.copyto(sink, rows, casting="same_kind")
        chunk[0] += 1

    t0 = time.perf_counter()
    one_chunk()
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    one_chunk()
    per = time.perf_counter() - t0
    k = max(2, int(seconds / max(per, 1e-6)))
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(k):
            one_chunk()
        rates.append(n * horizon * k / (time.perf_counter() - t0))
    finite = bool(np.isfinite(sink).all())
    res = {"kind": "sim_chunks", "source": source, "nworld": n, "horizon": horizon,
           "chunks_per_repeat": k, "first_chunk_s": t_first, "rates": rates,
           "sim_chunks_steps_per_s": float(np.median(rates)), "obs_finite": finite,
           "nconmax": sim.nconmax, "njmax": sim.njmax,
           "iteration_limit_hits": sim.iteration_limit_hits}
    sim.close()
    return res


def run_calibrate(lumos: str, args: list[str], timeout: float) -> dict:
    t0 = time.perf_counter()
    res = subprocess.run([lumos, "calibrate", *args, "--json"], capture_output=True, text=True,
                         timeout=timeout)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"lumos calibrate {' '.join(args)} failed ({res.returncode}): "
                           f"{res.stderr.strip()[-2000:]}")
    r = json.loads(res.stdout)
    r["wall_s"] = wall
    return r


def bench_e2e(lumos: str, source: str, backend: str, n: int | None, rollouts: int,
              repeats: int, out_dir: Path, sims: int = 1, threads: int = 1,
              timeout: float = 300) -> dict:
    task, horizon, sequences, _ = E2E_TASKS[source]
    args = ["--task", task, "--backend", backend, "--sims", str(sims), "--threads", str(threads),
            "--rollouts", str(rollouts), "--horizon", str(horizon), "--sequences", str(sequences),
            "--seed", "7"]
    if n is not None:
        args += ["--chunk-worlds", str(n)]
    runs = []
    for i in range(repeats):
        out = out_dir / f"{task}-{backend}-{n}-{i}.json"
        r = run_calibrate(lumos, args + ["--out", str(out)], timeout)
        keep = ("env_steps_per_s", "target_steps_per_s", "sampling_s", "fit_s", "wall_s",
                "target_samples", "source_samples", "undo_error_max", "condition_number",
                "rank", "horizon", "sequences", "target", "source_accounting")
        runs.append({k: r.get(k) for k in keep})
    rates = [r["env_steps_per_s"] for r in runs]
    return {"kind": f"{backend}_e2e", "source": source, "task": task, "backend": backend,
            "nworld": n, "rollouts": rollouts, "sims": sims, "threads": threads,
            "horizon": horizon, "sequences": sequences, "args": args, "runs": runs,
            "rates": rates, "e2e_steps_per_s": float(np.median(rates))}


def check_parity(source: str, device: str, n: int = 64, steps: int = 3) -> dict:
    """max |warp - cpu| per env step on the GPU (same seeds and actions), for the record."""
    from lumos_bridge.backend_warp import WarpSimulator

    w = WarpSimulator(source, device=device, reset_draw="pcg64")  # the CPU backend's states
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

    w = WarpSimulator(source, device=device, reset_draw="pcg64")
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


def run_e2e(ns, report: dict, save) -> None:
    out_dir = Path(ns.out).parent / "maps"
    out_dir.mkdir(parents=True, exist_ok=True)
    cpu_rollouts = dict((k, int(v)) for k, v in (x.split(":") for x in ns.cpu_rollouts.split(",")))

    def attempt(what: dict, fn):
        try:
            r = fn()
            report["results"].append(r)
            return r
        except Exception as e:  # noqa: BLE001 - recorded, the other numbers are kept
            report["errors"].append({**what, "error": repr(e), "trace": traceback.format_exc()})
            log(f"{what} FAILED: {e!r}")
            return None
        finally:
            save()

    for src in ns.sources:
        task, horizon, sequences, dim = E2E_TASKS[src]
        cap = runtime_chunk_cap(horizon, dim)
        if not ns.skip_cpu and src in cpu_rollouts:
            r = attempt({"source": src, "kind": "cpu_e2e"}, lambda: bench_e2e(
                ns.lumos_bin, src, "cpu", None, cpu_rollouts[src], ns.repeats,
                out_dir, sims=ns.cpu_sims, threads=ns.cpu_threads_per_sim))
            if r:
                log(f"{src:12s} cpu e2e  {ns.cpu_sims}x{ns.cpu_threads_per_sim}: "
                    f"{r['e2e_steps_per_s']:12,.0f} env-steps/s {np.round(r['rates'], -3)}")
        for n in ns.nworld:
            sim = attempt({"source": src, "kind": "sim_chunks", "nworld": n}, lambda: bench_sim_chunks(
                src, n, horizon, ns.seconds, ns.repeats, ns.device))
            if sim is None:
                continue
            rate = sim["sim_chunks_steps_per_s"]
            per_run = 2 * sequences * horizon  # samples per rollout index over roles x sequences
            rollouts = max(n, int(round(rate * ns.e2e_seconds / per_run / n)) * n)
            if n > cap:
                report["errors"].append({"source": src, "kind": "warp_e2e", "nworld": n,
                                         "error": f"skipped: the runtime caps chunks at {cap} "
                                                  f"worlds for horizon {horizon}, dim {dim}"})
                log(f"{src:12s} warp {n:6d}: sim alone {rate:12,.0f}  e2e skipped (runtime "
                    f"chunk cap {cap})")
                save()
                continue
            e2e = attempt({"source": src, "kind": "warp_e2e", "nworld": n}, lambda: bench_e2e(
                ns.lumos_bin, src, "warp", n, rollouts, ns.repeats, out_dir))
            msg = f"{src:12s} warp {n:6d}: sim alone {rate:12,.0f}"
            if e2e:
                e2e["sim_chunks_steps_per_s"] = rate
                e2e["ratio_to_sim"] = e2e["e2e_steps_per_s"] / rate
                msg += (f"  e2e {e2e['e2e_steps_per_s']:12,.0f} ({e2e['ratio_to_sim']:.2f}x) "
                        f"{np.round(e2e['rates'], -3)}")
                save()
            log(msg)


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
    p.add_argument("--e2e", action="store_true",
                   help="simulator alone vs end to end vs CPU end to end (see the docstring)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--e2e-seconds", type=float, default=4.0,
                   help="target sampling time of one end-to-end run")
    p.add_argument("--lumos-bin", default=os.environ.get("LUMOS_BIN", "target/release/lumos"))
    p.add_argument("--cpu-sims", type=int, default=16)
    p.add_argument("--cpu-threads-per-sim", type=int, default=1)
    p.add_argument("--cpu-rollouts", default="halfcheetah:20000,ant:512",
                   help="rollouts per sequence of the CPU end-to-end runs, per source")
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
    if ns.e2e:
        run_e2e(ns, report, save)
        save()
        log(f"wrote {out}")
        return 0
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
