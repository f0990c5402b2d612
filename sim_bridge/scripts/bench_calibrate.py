"""Calibration throughput: lumos end to end against raw mujoco.rollout and Gymnasium vector envs.

All three run in the same invocation, on the same task, threads and batch, and are
reported as medians over `--repeats` runs and as ratios to raw `mujoco.rollout`:

- raw:      mujoco.rollout of `--worlds` rollouts of `horizon - 1` env steps (open-loop
            uniform-random actions), states only: the physics floor.
- lumos:    `lumos calibrate --task <task> --json`: simulator process(es) -> iceoryx2 ->
            Rust accumulators -> LUMOS-LIN fit; its own `env_steps_per_s` (observations
            accumulated per second of sampling, source and target roles together).
- sync/async: Gymnasium SyncVectorEnv(8) / AsyncVectorEnv(2) stepping random actions.

An "env step" is one observation of one rollout (horizon H gives H per rollout: s_0 and
H - 1 stepped states) for raw and lumos; one vector-env step per world for Gymnasium.

    python sim_bridge/scripts/bench_calibrate.py --task halfcheetah --rollouts 4096 --repeats 3

Scaling mode (`--sims-list 1,2,4 [--worlds-list 64,256,1024]`): lumos alone over the grid
of simulator processes x worlds per chunk, the same total MuJoCo threads (`--threads`,
split evenly over the processes, at least 1 each), with raw mujoco.rollout at `--threads`
in the same run as the reference; medians of `--repeats`.

    python sim_bridge/scripts/bench_calibrate.py --task halfcheetah --threads 4 \
        --sims-list 1,2,4 --worlds-list 64,256,1024 --out docs/results/bench/scaling.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "sim_bridge"))
from lumos_bridge.machine import machine_line  # noqa: E402


@dataclasses.dataclass
class Args:
    task: str = "halfcheetah"          # source task to time (its rotated copy is calibrated)
    rollouts: int = 4096               # rollouts per role for lumos; same count for raw
    worlds: int = 256                  # mujoco.rollout batch (= lumos chunk size)
    threads: int = 2
    repeats: int = 3
    vector_steps: int = 3000           # steps per Gymnasium vector-env measurement
    out: str = ""                      # write JSON results here
    sims_list: str = ""                # scaling mode: simulator process counts, e.g. 1,2,4
    worlds_list: str = ""              # scaling mode: worlds per chunk, e.g. 64,256,1024


GYM_IDS = {"halfcheetah": "HalfCheetah-v5", "swimmer": "Swimmer-v5", "walker2d": "Walker2d-v5",
           "ant": "Ant-v5"}
TARGETS = {"halfcheetah": "rotated-halfcheetah", "swimmer": "rotated-swimmer",
           "walker2d": "rotated-walker2d", "ant": "rotated-ant"}


def bench_raw(a: Args, horizon: int) -> float:
    import gymnasium as gym
    import mujoco
    from mujoco import rollout

    env = gym.make(GYM_IDS[a.task])
    model = env.unwrapped.model
    fs = env.unwrapped.frame_skip
    data = [mujoco.MjData(model) for _ in range(a.threads)]
    rng = np.random.default_rng(0)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(model, spec)
    base = np.zeros(nstate)
    d0 = mujoco.MjData(model)
    mujoco.mj_getState(model, d0, base, spec)
    lo, hi = model.actuator_ctrlrange.T
    nstep = (horizon - 1) * fs
    with rollout.Rollout(nthread=a.threads) as r:
        t0 = time.perf_counter()
        done = 0
        while done < a.rollouts:
            n = min(a.worlds, a.rollouts - done)
            init = np.tile(base, (n, 1))
            init[:, 1:1 + model.nq] += rng.uniform(-0.1, 0.1, (n, model.nq))
            act = rng.uniform(lo, hi, (horizon - 1, model.nu))
            ctrl = np.repeat(act, fs, axis=0)[None].repeat(n, axis=0)
            r.rollout(model, data, init, ctrl)
            done += n
        dt = time.perf_counter() - t0
    env.close()
    return a.rollouts * horizon / dt


def bench_lumos(a: Args, sims: int = 1, worlds: int | None = None, threads: int | None = None) -> dict:
    binary = os.environ.get("LUMOS_BIN", str(ROOT / "target/release/lumos"))
    cmd = [binary, "calibrate", "--task", TARGETS[a.task], "--rollouts", str(a.rollouts),
           "--chunk-worlds", str(worlds or a.worlds), "--threads", str(threads or a.threads),
           "--sims", str(sims),
           "--out", "/tmp/lumos-bench-map.json", "--json"]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(f"lumos failed: {res.stderr.strip()}")
    return json.loads(res.stdout)


def bench_vector(a: Args, asynchronous: bool) -> float:
    import gymnasium as gym

    n = 2 if asynchronous else 8
    make = lambda: gym.make(GYM_IDS[a.task])  # noqa: E731
    envs = (gym.vector.AsyncVectorEnv if asynchronous else gym.vector.SyncVectorEnv)([make] * n)
    envs.reset(seed=0)
    envs.action_space.seed(0)
    t0 = time.perf_counter()
    for _ in range(a.vector_steps // n):
        envs.step(envs.action_space.sample())
    dt = time.perf_counter() - t0
    envs.close()
    return (a.vector_steps // n) * n / dt


def int_list(text: str, flag: str) -> list[int]:
    try:
        xs = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"bench_calibrate: {flag} must be comma-separated integers, got '{text}'") from None
    if not xs or min(xs) < 1:
        raise SystemExit(f"bench_calibrate: {flag} must list positive integers, got '{text}'")
    return xs


def scaling(a: Args, command: str) -> None:
    sims_list = int_list(a.sims_list or "1", "--sims-list")
    worlds_list = int_list(a.worlds_list or str(a.worlds), "--worlds-list")
    rows = []
    raw = []
    for sims in sims_list:
        for worlds in worlds_list:
            per = max(1, a.threads // sims)  # same cores in all: threads split over processes
            runs = [bench_lumos(a, sims, worlds, per)["env_steps_per_s"] for _ in range(a.repeats)]
            rows.append({"sims": sims, "worlds": worlds, "threads_per_sim": per,
                         "steps_per_s": statistics.median(runs), "runs": runs})
            print(f"sims {sims} worlds {worlds} threads/sim {per}: {rows[-1]['steps_per_s']:.0f} env steps/s", flush=True)
    horizon = bench_lumos(a, 1, a.worlds, a.threads)["horizon"]
    raw = [bench_raw(a, horizon) for _ in range(a.repeats)]
    med_raw = statistics.median(raw)
    for r in rows:
        r["ratio_to_raw"] = r["steps_per_s"] / med_raw
    result = {"bench": "calibrate-scaling", "task": a.task, "target_task": TARGETS[a.task],
              "rollouts_per_role": a.rollouts, "total_threads": a.threads, "repeats": a.repeats,
              "raw_steps_per_s": med_raw, "raw_runs": raw, "rows": rows,
              "command": command, "machine": machine_line()}
    print(json.dumps(result, indent=2))
    if a.out:
        Path(a.out).write_text(json.dumps(result, indent=2) + "\n")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in dataclasses.fields(Args):
        p.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default)
    a = Args(**vars(p.parse_args()))
    command = " ".join(["python", "sim_bridge/scripts/bench_calibrate.py", *sys.argv[1:]])
    if a.sims_list or a.worlds_list:
        scaling(a, command)
        return
    raw, lumos, lumos_target, sync, asyn = [], [], [], [], []
    for i in range(a.repeats):
        rep = bench_lumos(a)
        horizon = rep["horizon"]
        lumos.append(rep["env_steps_per_s"])
        lumos_target.append(rep["target_steps_per_s"])
        raw.append(bench_raw(a, horizon))
        sync.append(bench_vector(a, False))
        asyn.append(bench_vector(a, True))
        print(f"repeat {i}: raw {raw[-1]:.0f}/s  lumos {lumos[-1]:.0f}/s  "
              f"sync {sync[-1]:.0f}/s  async {asyn[-1]:.0f}/s", flush=True)
    med = {k: statistics.median(v) for k, v in
           dict(raw=raw, lumos=lumos, lumos_target=lumos_target, sync=sync, asyn=asyn).items()}
    result = {
        "task": a.task, "target_task": TARGETS[a.task], "horizon": horizon,
        "rollouts_per_role": a.rollouts, "worlds": a.worlds, "threads": a.threads,
        "repeats": a.repeats, "machine": machine_line(), "command": command,
        "median_steps_per_s": med,
        "ratio_lumos_to_raw": med["lumos"] / med["raw"],
        "ratio_lumos_to_sync_vector": med["lumos"] / med["sync"],
        "ratio_lumos_to_async_vector": med["lumos"] / med["asyn"],
        "runs": dict(raw=raw, lumos=lumos, sync=sync, asyn=asyn),
    }
    print(json.dumps(result, indent=2))
    if a.out:
        Path(a.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
