#!/usr/bin/env python
"""Deployment-loop latency: `lumos deploy` (iceoryx2, Rust runtime and policy process)
against the same loop over Unix domain sockets written the straightforward way (pickle,
one Python process per hop, numpy for U, the TorchScript policy from Python), in one run.

    .venv/bin/python sim_bridge/scripts/bench_deploy.py --task rotated-halfcheetah --repeats 3

Both loops: simulator process -> undo process (U^ applied) -> policy process -> simulator,
one world, the same map, policy and seeds. Whole loop = simulator publishes its observation
-> simulator holds the actions (physics excluded), timed in the simulator. Runtime hop =
observation received -> lifted observation sent, timed in the undo process. Medians over
repeats of each run's percentiles; ratio = socket / lumos.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pickle
import platform
import socket
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from multiprocessing import Process
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "sim_bridge"))

from lumos_bridge import map_file  # noqa: E402
from lumos_bridge.machine import cpu_model  # noqa: E402


@dataclass
class Args:
    task: str = "rotated-halfcheetah"
    undo: str | None = None
    """map file (default models/maps/paper-budget/<task>.json)"""
    steps: int = 3000
    """loop steps per run (episodes of --episode-steps)"""
    episode_steps: int = 1000
    repeats: int = 3
    modes: str = "spin,polite"
    """lumos wait modes to run"""
    out: str | None = None


def parse_args() -> Args:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        p.add_argument("--" + f.name.replace("_", "-"), type=type(f.default) if f.default is not None else str,
                       default=f.default)
    return Args(**vars(p.parse_args()))


def pct(x: np.ndarray) -> dict:
    return {"count": int(x.size), "p50_us": float(np.percentile(x, 50)), "p99_us": float(np.percentile(x, 99)),
            "p999_us": float(np.percentile(x, 99.9)), "max_us": float(x.max())}


# --- the socket baseline ------------------------------------------------------------------
def send_msg(sock: socket.socket, obj) -> None:
    data = pickle.dumps(obj)
    sock.sendall(struct.pack("<I", len(data)) + data)


def recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise EOFError
        buf += chunk
    return bytes(buf)


def recv_msg(sock: socket.socket):
    (n,) = struct.unpack("<I", recv_exact(sock, 4))
    return pickle.loads(recv_exact(sock, n))


def listen(path: str) -> socket.socket:
    srv = socket.socket(socket.AF_UNIX)
    srv.bind(path)
    srv.listen(1)
    return srv


def connect(path: str) -> socket.socket:
    """Connects to `path`, retrying until the process that listens there is up."""
    out = socket.socket(socket.AF_UNIX)
    while True:
        try:
            out.connect(path)
            return out
        except OSError:
            time.sleep(0.01)


def serve_undo(path_in: str, path_out: str, a: np.ndarray, b: np.ndarray, result: str) -> None:
    srv = listen(path_in)
    out = connect(path_out)
    conn, _ = srv.accept()
    hops = []
    try:
        while True:
            obs = recv_msg(conn)
            if obs is None:
                break
            t0 = time.perf_counter_ns()
            send_msg(out, a @ obs + b)
            hops.append((time.perf_counter_ns() - t0) / 1e3)
    except EOFError:
        pass
    send_msg(out, None)
    np.save(result, np.asarray(hops))


def serve_policy(path_in: str, path_out: str, source: str, low, high) -> None:
    from lumos_bridge.policy import SourcePolicy

    pol = SourcePolicy(source, np.asarray(low), np.asarray(high))
    srv = listen(path_in)
    out = connect(path_out)
    conn, _ = srv.accept()
    while True:
        x = recv_msg(conn)
        if x is None:
            send_msg(out, None)
            break
        send_msg(out, pol.act(x[None, :])[0])


def socket_loop(task: str, a: np.ndarray, b: np.ndarray, steps: int, episode_steps: int, seed: int) -> dict:
    from lumos_bridge.tasks import make_simulator

    sim = make_simulator(task, "target", 1)
    sim.max_episode_steps = episode_steps
    if hasattr(sim, "base"):
        sim.base.max_episode_steps = episode_steps
    d = tempfile.mkdtemp()
    p_undo, p_pol, p_sim = (os.path.join(d, n) for n in ("undo", "policy", "sim"))
    hop_file = os.path.join(d, "hops.npy")
    srv = listen(p_sim)
    src = json.loads((ROOT / "models/tasks" / f"{task}.json").read_text())["source"]
    procs = [Process(target=serve_policy, args=(p_pol, p_sim, src, sim.act_low, sim.act_high)),
             Process(target=serve_undo, args=(p_undo, p_pol, a, b, hop_file))]
    for p in procs:
        p.start()
    conn, _ = srv.accept()  # the policy process connected to us
    out = connect(p_undo)
    obs = sim.reset([(seed, 7, 0)])
    lat = np.empty(steps)
    ret = 0.0
    for t in range(steps):
        t0 = time.perf_counter_ns()
        send_msg(out, obs[0].astype(np.float32))
        act = recv_msg(conn)
        lat[t] = (time.perf_counter_ns() - t0) / 1e3
        obs, r, term, trunc = sim.step(np.asarray(act)[None, :])
        ret += float(r[0])
    send_msg(out, None)
    recv_msg(conn)
    for p in procs:
        p.join(timeout=10)
    hops = np.load(hop_file)
    sim.close()
    return {"whole_loop": pct(lat), "runtime_hop": pct(hops), "return_sum": ret}


# --- lumos ----------------------------------------------------------------------------------
def lumos_loop(task: str, undo: str, steps: int, episode_steps: int, mode: str, seed: int) -> dict:
    episodes = max(1, steps // episode_steps)
    cmd = [os.environ.get("LUMOS_BIN", str(ROOT / "target/release/lumos")), "deploy", "--task", task, "--undo", undo, "--rows", "lifted",
           "--episodes", str(episodes), "--max-episode-steps", str(episode_steps), "--wait", mode,
           "--seed", str(seed), "--json"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if res.returncode != 0:
        raise SystemExit(f"lumos deploy failed: {res.stderr.strip()}")
    row = json.loads(res.stdout)["rows"][0]
    return {"whole_loop": row["whole_loop"], "runtime_hop": row["runtime_hop"], "return_mean": row["return_mean"]}


def host_probe() -> float:
    """Median µs of a fixed single-threaded Python workload, timed before each repeat.

    A guest VM's speed moves with its host's load: session 11 saw the socket loop and the
    lumos loop slow down together by up to 2x between repeats a minute apart, on a machine
    running nothing else. The same fixed work timed before every repeat shows how far the
    host itself moved during a run. It is a snapshot: on session 11's VM it varied 2x while
    its rank correlation with the loops' p50 stayed below 0.3, because the host changes
    speed within a repeat too (docs/BENCHMARKS.md)."""
    ts = []
    for _ in range(31):
        t = time.perf_counter_ns()
        sum(i * i for i in range(5000))
        ts.append((time.perf_counter_ns() - t) / 1e3)
    return float(np.median(ts))


def cpu_ticks() -> tuple[int, int] | None:
    """(steal, total) jiffies of all CPUs from /proc/stat; None where there is none.

    Steal is the time the hypervisor kept a runnable vCPU off its physical core: the one
    host interference a guest can count directly."""
    try:
        f = Path("/proc/stat").read_text().split("\n", 1)[0].split()
    except OSError:
        return None
    if f[0] != "cpu" or len(f) < 9:
        return None
    v = [int(x) for x in f[1:]]
    return v[7], sum(v[:8])


def with_steal(run) -> dict:
    """Runs `run()` and adds the fraction of CPU time stolen by the host meanwhile."""
    t0 = cpu_ticks()
    r = run()
    t1 = cpu_ticks()
    r["host_steal_fraction"] = ((t1[0] - t0[0]) / max(1, t1[1] - t0[1])) if t0 and t1 else None
    return r


def average_ranks(v: list[float]) -> np.ndarray:
    """Ranks 0..n-1 with ties given the mean of their ranks (steal is often exactly 0)."""
    a = np.asarray(v, dtype=float)
    order = np.argsort(a, kind="stable")
    ranks = np.empty(len(a))
    ranks[order] = np.arange(len(a))
    for value in np.unique(a):
        tied = a == value
        ranks[tied] = ranks[tied].mean()
    return ranks


def spearman(x: list[float], y: list[float]) -> float | None:
    """Spearman rank correlation of two equal-length lists, ties averaged (None below 3
    points or without spread)."""
    if len(x) < 3:
        return None
    rx, ry = average_ranks(x), average_ranks(y)
    if rx.std() == 0 or ry.std() == 0:
        return None
    return float(np.corrcoef(rx, ry)[0, 1])


def median_of(runs: list[dict], key: str, field: str) -> float:
    return float(np.median([r[key][field] for r in runs]))


def main() -> None:
    args = parse_args()
    undo = args.undo or str(ROOT / "models/maps/paper-budget" / f"{args.task}.json")
    m = map_file.read(undo)
    a = np.asarray(m["a"], np.float32)
    b = np.asarray(m["b"] if m.get("b") is not None else np.zeros(a.shape[0]), np.float32)
    results: dict = {"socket": []}
    modes = [x for x in args.modes.split(",") if x]
    for mode in modes:
        results[f"lumos_{mode}"] = []
    t0 = time.time()
    probes: list[float] = []
    for rep in range(args.repeats):
        probes.append(host_probe())
        for mode in modes:
            results[f"lumos_{mode}"].append(with_steal(lambda: lumos_loop(args.task, undo, args.steps, args.episode_steps, mode, rep)))
        results["socket"].append(with_steal(lambda: socket_loop(args.task, a, b, args.steps, args.episode_steps, rep)))
        print(f"[{time.time() - t0:.0f} s] repeat {rep + 1}/{args.repeats} done", flush=True)
    summary = {}
    for name, runs in results.items():
        summary[name] = {k: {f: median_of(runs, k, f) for f in ("p50_us", "p99_us", "p999_us", "max_us")}
                         for k in ("whole_loop", "runtime_hop")}
    for mode in modes:
        s, l = summary["socket"], summary[f"lumos_{mode}"]
        summary[f"ratio_socket_over_lumos_{mode}"] = {
            k: {f: s[k][f] / l[k][f] for f in ("p50_us", "p99_us")} for k in ("whole_loop", "runtime_hop")}
    # How much the host itself moved during the run, and whether the loops moved with it.
    summary["host_probe"] = {
        "per_repeat_us": probes,
        "max_over_min": max(probes) / min(probes),
        "spearman_vs_socket_whole_p50": spearman(probes, [r["whole_loop"]["p50_us"] for r in results["socket"]]),
        **{f"spearman_vs_lumos_{m}_hop_p50": spearman(probes, [r["runtime_hop"]["p50_us"] for r in results[f"lumos_{m}"]])
           for m in modes},
    }
    # Host steal during each run, and whether the hop's tail followed it.
    steal = {name: [r["host_steal_fraction"] for r in runs] for name, runs in results.items()}
    summary["host_steal"] = {
        "max_fraction": max((x for v in steal.values() for x in v if x is not None), default=None),
        **{f"spearman_vs_lumos_{m}_hop_p99": spearman(steal[f"lumos_{m}"], [r["runtime_hop"]["p99_us"] for r in results[f"lumos_{m}"]])
           if all(x is not None for x in steal[f"lumos_{m}"]) else None for m in modes},
    }
    out = {"task": args.task, "undo": undo, "steps": args.steps, "repeats": args.repeats,
           "machine": f"{platform.node()} {os.cpu_count()} cpus ({cpu_model() or 'unknown cpu'}), load {os.getloadavg()}",
           "command": " ".join(sys.argv), "summary": summary, "runs": results}
    text = json.dumps(out, indent=1)
    if args.out:
        Path(args.out).write_text(text)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
