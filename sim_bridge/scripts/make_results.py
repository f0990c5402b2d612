#!/usr/bin/env python
"""docs/RESULTS.md and its PNG plots, from the committed result JSONs only.

    .venv/bin/python sim_bridge/scripts/make_results.py

Every table is printed from a file under docs/results/ and names the command that wrote
that file and the machine it ran on (from the file where it records them). A section whose
file is missing says so and gives the command to make it; nothing here measures or invents
a number. Plots go to docs/results/plots/. Rerun after any result file changes.
"""

from __future__ import annotations

import argparse
import glob
import json
import shlex
import math
import sys
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402,F401

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).resolve().parent))
import sample_efficiency as se  # noqa: E402

# Commands of result files that do not record their own (written before they did).
KNOWN_COMMANDS = {
    "bench/calibrate_halfcheetah.json":
        "python sim_bridge/scripts/bench_calibrate.py --task halfcheetah --rollouts 2048 --repeats 5 "
        "--out docs/results/bench/calibrate_halfcheetah.json  (PPO trainings paused)",
    "bench/fit.json": "target/release/lumos bench fit --json > docs/results/bench/fit.json",
}
NOTES = {
    "bench/ingest.json": "Measured at load average 13 (the 2-core VM shared with two PPO trainings and other "
                         "helpers' builds): the two-thread transport row is mostly scheduling; rerun on a quiet "
                         "machine before quoting it.",
    "deploy/latency-quiet-vm-s9-fusion-ant.json": "The 105 x 1050 map is only a shape (its quality does not matter "
                         "for latency): `lumos calibrate --task fusion-ant --rollouts 8 --source-rollouts 8 --horizon 64 "
                         "--sims 1 --out runs/s9/fa.json` (report: `deploy/latency-quiet-vm-s9-fusion-ant.calibrate-report.json`). "
                         "The p99s on this VM swing up to 4x between identical runs (docs/BENCHMARKS.md, session 9).",
    "deploy/latency-quiet-vm-s11-fusion-ant.json": "The 105 x 1050 map is only a shape: `lumos calibrate --task fusion-ant "
                         "--rollouts 8 --source-rollouts 8 --horizon 64 --sims 1 --json --out runs/s11/lat/fa.json` (report: "
                         "`deploy/latency-quiet-vm-s11-fusion-ant.calibrate-report.json`); run B uses the same map. The host "
                         "changed speed during both runs (docs/BENCHMARKS.md, session 11).",
    "deploy/latency-quiet-vm-s11b-fusion-ant.json": "The same 105 x 1050 map as run A (`runs/s11/lat/fa.json`). Run B "
                         "records a host probe per repeat (`summary.host_probe`): it varied 1.9x with nothing else running.",
    "deploy/latency-quiet-vm-s11c-fusion-ant.json": "The same 105 x 1050 map as run A. Run C also records the host's steal "
                         "fraction per run (`summary.host_steal`): up to 6 %, rank-correlated 0.61 with the spin hop's p99.",
}
KNOWN_MACHINES = {
    "bench/calibrate_halfcheetah.json": "the project's 2-core x86-64 VM (AMD EPYC), quiet (docs/BENCHMARKS.md)",
    "bench/fit.json": "the project's 2-core x86-64 VM (AMD EPYC), loaded: two PPO trainings, other helpers' jobs",
}


def load(results: Path, rel: str) -> dict | None:
    p = results / rel
    return json.loads(p.read_text()) if p.is_file() else None


def fmt(x: float | str | None, digits: int = 3) -> str:
    if isinstance(x, str):  # JSON has no inf: reports write a non-finite value as a string
        return x
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    if abs(x) >= 1000:
        return f"{x:,.0f}"
    return f"{x:.{digits}g}"


def mean_se(values: list[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (0 for a single value)."""
    m = sum(values) / len(values)
    if len(values) < 2:
        return m, 0.0
    return m, (sum((x - m) ** 2 for x in values) / (len(values) - 1) / len(values)) ** 0.5


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


class Doc:
    def __init__(self, results: Path, plots: Path, out: Path):
        self.results, self.plots, self.out = results, plots, out
        self.parts: list[str] = []
        plots.mkdir(parents=True, exist_ok=True)

    def add(self, text: str) -> None:
        self.parts.append(text.rstrip() + "\n")

    def provenance(self, rel: str, obj: dict | None) -> None:
        cmd = (obj or {}).get("command") or KNOWN_COMMANDS.get(rel, "(not recorded)")
        mach = (obj or {}).get("machine") or KNOWN_MACHINES.get(rel, "(not recorded)")
        if isinstance(mach, dict):
            mach = ", ".join(f"{k} {v}" for k, v in mach.items())
        self.add(f"File `docs/results/{rel}`. Command: `{cmd}`. Machine: {mach}.")

    def missing(self, rel: str, cmd: str) -> None:
        self.add(f"*Not measured yet* (no `docs/results/{rel}`). Command: `{cmd}`.")

    def figure(self, fig, name: str, caption: str) -> None:
        path = self.plots / name
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        rel = path.relative_to(self.out.parent)
        self.add(f"![{caption}]({rel.as_posix()})")


# --------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------
def calibration_throughput(doc: Doc) -> None:
    doc.add("## 1. Calibration throughput: lumos vs raw `mujoco.rollout` and Gymnasium vector envs")
    files = sorted(glob.glob(str(doc.results / "bench" / "calibrate_*.json")))
    if not files:
        doc.missing("bench/calibrate_<task>.json", "target/release/lumos bench calibrate --json")
        return
    for f in files:
        rel = str(Path(f).relative_to(doc.results))
        d = json.loads(Path(f).read_text())
        med = d["median_steps_per_s"]
        names = {"raw": "raw `mujoco.rollout` (states only)", "lumos": "**lumos end to end**",
                 "sync": "Gymnasium `SyncVectorEnv`", "asyn": "Gymnasium `AsyncVectorEnv`"}
        rows = [[names[k], fmt(med[k]), f"{med[k] / med['raw']:.2f}"] for k in ("raw", "lumos", "sync", "asyn")]
        doc.add(f"Task {d['target_task']} (source {d['task']}), horizon {d['horizon']}, {d['rollouts_per_role']} "
                f"rollouts per role, {d['worlds']} worlds per chunk, {d['threads']} MuJoCo threads, medians of "
                f"{d['repeats']} repeats.")
        doc.add(table(["path", "env steps/s", "ratio to raw"], rows))
        doc.add(f"lumos / Sync = **{d['ratio_lumos_to_sync_vector']:.1f}x**, lumos / Async = "
                f"**{d['ratio_lumos_to_async_vector']:.1f}x**, lumos / raw = {d['ratio_lumos_to_raw']:.2f}.")
        doc.provenance(rel, d)
        fig, ax = plt.subplots(figsize=(6, 2.6))
        keys = ["raw", "lumos", "sync", "asyn"]
        ax.barh([n.replace("*", "").replace("`", "") for n in (names[k] for k in keys)], [med[k] for k in keys],
                color=["0.6", "C0", "C1", "C2"])
        ax.invert_yaxis()
        ax.set_xlabel("env steps/s")
        ax.set_title(f"calibration throughput, {d['target_task']}")
        doc.figure(fig, f"calibrate_{d['task']}.png", "calibration throughput")
    scaling = load(doc.results, "bench/scaling.json")
    doc.add("### Scaling with simulator processes and worlds per process")
    if scaling is None:
        doc.missing("bench/scaling.json", "python sim_bridge/scripts/bench_calibrate.py --task halfcheetah --threads 2 --sims-list 1,2,4 --worlds-list 64,256,1024 --out docs/results/bench/scaling.json")
    else:
        rows = [[str(r["sims"]), str(r["worlds"]), str(r["threads_per_sim"]), fmt(r["steps_per_s"]),
                 f"{r['ratio_to_raw']:.2f}"] for r in scaling["rows"]]
        doc.add(f"{scaling['target_task']}, {scaling['rollouts_per_role']} rollouts per role, "
                f"{scaling['total_threads']} MuJoCo threads in all; raw `mujoco.rollout` at the same threads: "
                f"{fmt(scaling['raw_steps_per_s'])} env steps/s.")
        doc.add(table(["sim processes", "worlds per chunk", "threads per process", "lumos env steps/s",
                       "ratio to raw"], rows))
        doc.provenance("bench/scaling.json", scaling)


def ingest(doc: Doc) -> None:
    doc.add("## 2. Runtime ingest alone")
    d = load(doc.results, "bench/ingest.json")
    if d is None:
        doc.missing("bench/ingest.json", "target/release/lumos bench ingest --json > docs/results/bench/ingest.json")
        return
    rows = [[r["what"], fmt(r["gb_per_s"]), fmt(r.get("fraction_of_memcpy"))] for r in d["rows"]]
    doc.add(f"Batches of {d['batch_floats']:,} floats ({d['batch_bytes'] / 1024:.0f} KB), {d['batches']} per "
            f"measurement, medians of {d['repeats']} repeats.")
    doc.add(table(["path", "GB/s", "fraction of memcpy"], rows))
    obs = next((r["observations_per_s"] for r in d["rows"] if "observations_per_s" in r), None)
    if obs:
        doc.add(f"The transport path ingests {obs / 1e6:.1f}M observations/s, against the ~38k env steps/s "
                f"the simulators produce in section 1: ingest is not what limits calibration.")
    doc.provenance("bench/ingest.json", d)
    if "bench/ingest.json" in NOTES:
        doc.add(NOTES["bench/ingest.json"])


LATENCY_RUNS = (
    ("deploy/latency-gpubox-2cores.json", "2 quiet cores (the GPU machine's otherwise idle CPU, pinned to cores 0-1)"),
    ("deploy/latency-light.json", "the shared 2-core VM, lightly loaded"),
    ("deploy/latency-quiet-vm-s9-rotated-halfcheetah.json", "session 9's 2-core VM (Intel Xeon), quiet, dT = 17"),
    ("deploy/latency-quiet-vm-s9-rotated-ant.json", "session 9's 2-core VM (Intel Xeon), quiet, dT = 105"),
    ("deploy/latency-quiet-vm-s9-fusion-ant.json", "session 9's 2-core VM (Intel Xeon), quiet, dT = 1050 (105 x 1050 map)"),
    ("deploy/latency-quiet-vm-s11-rotated-halfcheetah.json", "session 11's 2-core VM (AMD EPYC Zen 4), quiet, run A, dT = 17"),
    ("deploy/latency-quiet-vm-s11-rotated-ant.json", "session 11's 2-core VM (AMD EPYC Zen 4), quiet, run A, dT = 105"),
    ("deploy/latency-quiet-vm-s11-fusion-ant.json", "session 11's 2-core VM (AMD EPYC Zen 4), quiet, run A, dT = 1050 (105 x 1050 map)"),
    ("deploy/latency-quiet-vm-s11b-rotated-halfcheetah.json", "session 11's 2-core VM (AMD EPYC Zen 4), quiet, run B, dT = 17"),
    ("deploy/latency-quiet-vm-s11b-rotated-ant.json", "session 11's 2-core VM (AMD EPYC Zen 4), quiet, run B, dT = 105"),
    ("deploy/latency-quiet-vm-s11b-fusion-ant.json", "session 11's 2-core VM (AMD EPYC Zen 4), quiet, run B, dT = 1050 (105 x 1050 map)"),
    ("deploy/latency-quiet-vm-s11c-rotated-ant.json", "session 11's 2-core VM (AMD EPYC Zen 4), quiet, run C, dT = 105"),
    ("deploy/latency-quiet-vm-s11c-fusion-ant.json", "session 11's 2-core VM (AMD EPYC Zen 4), quiet, run C, dT = 1050 (105 x 1050 map)"),
)


def deploy_latency(doc: Doc) -> None:
    doc.add("## 3. Deployment latency: lumos vs a Unix-socket loop")
    labels = {"socket": "socket baseline", "lumos_spin": "lumos `--wait spin`", "lumos_polite": "lumos `--wait polite`"}
    plotted = None
    for rel, where in LATENCY_RUNS:
        d = load(doc.results, rel)
        if d is None:
            doc.missing(rel, "target/release/lumos bench deploy --json")
            continue
        s = d["summary"]
        rows = []
        for k, lab in labels.items():
            if k in s:
                w, h = s[k]["whole_loop"], s[k]["runtime_hop"]
                rows.append([lab, fmt(w["p50_us"]), fmt(w["p99_us"]), fmt(h["p50_us"]), fmt(h["p99_us"])])
        doc.add(f"### On {where}\n\nTask {d['task']}, {d['steps']} steps, medians of {d['repeats']} runs' percentiles, µs.")
        doc.add(table(["loop", "whole loop p50", "p99", "runtime hop p50", "p99"], rows))
        for k in ("ratio_socket_over_lumos_spin", "ratio_socket_over_lumos_polite"):
            if k in s:
                doc.add(f"- {k.replace('_', ' ')}: whole loop p50 {s[k]['whole_loop']['p50_us']:.1f}x, "
                        f"p99 {s[k]['whole_loop']['p99_us']:.2f}x; hop p50 {s[k]['runtime_hop']['p50_us']:.1f}x.")
        doc.provenance(rel, d)
        if rel in NOTES:
            doc.add(NOTES[rel])
        plotted = plotted or s
    if plotted is None:
        return
    s = plotted
    fig, ax = plt.subplots(figsize=(6, 2.8))
    ks = [k for k in labels if k in s]
    x = range(len(ks))
    ax.bar([i - 0.2 for i in x], [s[k]["whole_loop"]["p50_us"] for k in ks], 0.4, label="whole loop p50")
    ax.bar([i + 0.2 for i in x], [s[k]["runtime_hop"]["p50_us"] for k in ks], 0.4, label="runtime hop p50")
    ax.set_xticks(list(x), [labels[k].replace("`", "") for k in ks])
    ax.set_yscale("log")
    ax.set_ylabel("µs")
    ax.legend()
    doc.figure(fig, "deploy_latency.png", "deployment latency (first table)")


GPU_E2E_FILES = ("gpu/gpu_e2e_halfcheetah_rest.json", "gpu/gpu_e2e_halfcheetah_8192_cpu.json",
                 "gpu/gpu_e2e_halfcheetah_32768.json", "gpu/gpu_e2e_ant_s4.json")


def gpu_e2e(doc: Doc) -> None:
    doc.add("## 7. Calibration on the GPU: warp simulators -> iceoryx2 -> runtime, against the 16-core CPU backend")
    rows: dict[tuple[str, str, int], dict] = {}
    cpu: dict[tuple[str, str], float] = {}
    found = []
    for rel in GPU_E2E_FILES:
        d = load(doc.results, rel)
        if d is None:
            continue
        found.append((rel, d))
        for r in d["results"]:
            key = (r["source"], d["gpu"].split(",")[0])
            if r["kind"] == "cpu_e2e":
                cpu[key] = r["e2e_steps_per_s"]
            elif r["kind"] in ("sim_chunks", "warp_e2e"):
                row = rows.setdefault((*key, r["nworld"]), {})
                row[r["kind"]] = r.get("e2e_steps_per_s") or r.get("sim_chunks_steps_per_s")
    if not found:
        doc.missing(GPU_E2E_FILES[-1], "python3 sim_bridge/scripts/gpu_bench.py --e2e (docs/WARP.md)")
        return
    out = []
    for (src, card, n), r in sorted(rows.items()):
        e2e, sim, c = r.get("warp_e2e"), r.get("sim_chunks"), cpu.get((src, card))
        out.append([src, card, str(n), fmt(e2e / 1e6 if e2e else None), fmt(sim / 1e6 if sim else None),
                    fmt(e2e / sim if e2e and sim else None, 2), fmt(c / 1e6 if c else None),
                    fmt(e2e / c if e2e and c else None, 3)])
    doc.add("Env steps/s (source + target samples accumulated over the runtime's sampling seconds), medians of "
            "the repeats in each file; CPU = the same calibration on the CPU backend, 16 simulator processes x "
            "1 thread, same machine and call. Ratios compare rows of one card only.")
    doc.add(table(["source", "card", "nworld", "end to end (M/s)", "simulator alone (M/s)", "e2e / sim",
                   "CPU 16x1 (M/s)", "e2e / CPU"], out))
    for rel, d in found:
        doc.add(f"File `docs/results/{rel}`. Command: `{d['command']}`. Machine: {d['gpu']}, {d['cpu_count']} CPUs, "
                f"mujoco {d['mujoco']}, warp {d['warp']}.")


def fit_time(doc: Doc) -> None:
    doc.add("## 4. LUMOS-LIN fit time")
    rel = "bench/fit.json"
    d = load(doc.results, rel)
    if d is None:
        doc.missing(rel, KNOWN_COMMANDS[rel])
    else:
        rows = [[str(r["d_t"]), str(r["d_s"]), str(r["equations"]), fmt(r["lumos_fit_ms"]),
                 fmt(r["numpy_lstsq_ms"]), f"{r['ratio_numpy_over_lumos']:.2f}"] for r in d["rows"]]
        doc.add(table(["d_T", "d_S", "equations", "lumos fit ms (faer SVD)", "numpy lstsq ms", "numpy / lumos"], rows))
        doc.provenance(rel, d)
    doc.add("MLP (LUMOS) training speed in epochs/s: docs/MLP.md (`bench_train`; 1.8-2.1 epochs/s on "
            "PolarHalfCheetah on this VM's CPU).")


# LUMOS sweeps of the sample-efficiency experiment: (results dir, label added to the method).
# Each is `sample_efficiency.py run --out docs/results/<dir>` then `summarize` into its own
# <dir>/summary.json against the same scratch curves.
SE_PLANS = [("sample_efficiency", ""), ("sample_efficiency_twin", ", ridge twin"),
            ("sample_efficiency_noise", ", weights noise"),
            ("sample_efficiency_design_snr", ", weights noise, design snr"),
            ("sample_efficiency_branch", ", branch in/out auto"),
            ("sample_efficiency_design_pool", ", branch in/out auto, design pool snr"),
            ("sample_efficiency_pixel", ", plain, no input norm")]


def matched_budgets(plans: list, task: str, scratch_curve: list[dict]) -> list[str]:
    """Per LUMOS budget of `task` (every plan), PPO's seed-mean return at its first evaluation
    at or after that many steps: 'B samples: PPO R at step S (LUMOS L)'."""
    budgets: dict[int, list[float]] = {}
    for _, _, d in plans:
        r = d["tasks"].get(task)
        for p in (r or {}).get("lumos", {}).get("curve", []):
            budgets.setdefault(p["samples"], []).append(p["lifted_mean"])
    curve = sorted(scratch_curve, key=lambda p: p["steps"])
    out = []
    for b in sorted(budgets):
        at = next((p for p in curve if p["steps"] >= b), None)
        if at is None:
            continue
        lum = " / ".join(fmt(x, 4) for x in budgets[b])
        out.append(f"{b:,} samples: PPO {fmt(at['return_mean'], 4)} at step {at['steps']:,} (LUMOS {lum})")
    return out


def sample_efficiency(doc: Doc) -> None:
    doc.add("## 5. Sample efficiency: target samples to 95 % of the source return")
    plans = [(sub, label, load(doc.results, f"{sub}/summary.json")) for sub, label in SE_PLANS]
    plans = [(sub, label, d) for sub, label, d in plans if d is not None]
    if not plans:
        rel = "sample_efficiency/summary.json"
        doc.missing(rel, "python sim_bridge/scripts/sample_efficiency.py summarize --lumos "
                         "docs/results/sample_efficiency --scratch docs/results/sample_efficiency/scratch "
                         "--out docs/results/sample_efficiency/summary.json")
        return
    doc.add("LUMOS: `lumos calibrate` at each target budget and seed, then `lumos deploy` (10 episodes, "
            "the same 10 initial states for every budget). Scratch PPO: `scratch_ppo.py` with the zoo "
            "settings of the source task, deterministic evaluation on the first 5 of those initial states. "
            "Samples to 95 %: the smallest budget (LUMOS) or first evaluation step (PPO) whose mean over "
            "seeds reaches 0.95 × the source return; '>' marks a method that never reached it in what it ran, "
            "so a ratio with '>' is a lower bound. 'lin' is plain least squares; 'lin, ridge twin' is "
            "`--ridge twin` (the ridge chosen on the source calibrated against itself, docs/CALIBRATION.md); "
            "'lin, weights noise' is `--weights noise` (each per-step equation weighted by its noise variance); "
            "'lin, weights noise, design snr' adds `--actions design --design-criterion snr --design-budget 2048` "
            "(sequences searched on the source only, docs/DESIGN_ACTIONS.md); "
            "'mlp, branch in/out auto' is session 13's LUMOS recipe, `--branch-inputs auto --branch-outputs auto "
            "--branch-margin 1` (the non-linear branch reads and writes only the components chosen from the data, "
            "docs/MLP.md); 'mlp, branch in/out auto, design pool snr' adds `--actions design --design-criterion snr "
            "--design-budget 16000` (`--design-search pool`: 500 of 2,000 seeded random sequences chosen greedily on the "
            "source, docs/DESIGN_ACTIONS.md session 16); 'mlp, plain, no input norm' is `--mlp-arch plain "
            "--no-input-norm` on source-anchored sequences (PixelCartPole, docs/MLP.md session 25). Under each "
            "task's tables, 'matched budgets' gives PPO's return at its first evaluation at or after each LUMOS "
            "budget, so PPO has had at least as many target samples there (LUMOS values in the order of the tables above).")
    rows = []
    for _, label, d in plans:
        for task, r in d["tasks"].items():
            L, S = r["lumos"], r["scratch"]
            lum = (("" if L.get("reached") else ">") + f"{L['samples_to_95']:,}") if "reached" in L else "n/a"
            scr = (("" if S.get("reached") else ">") + f"{S['steps_to_95']:,}") if "reached" in S else "not run"
            ratio = "n/a" if r["ratio"] is None else (">" if r["ratio_is_lower_bound"] else "") + f"{r['ratio']:.0f}x"
            rows.append([task, (L.get("method") or "") + label, fmt(r["source_return"], 4), fmt(r["threshold"], 4),
                         lum, f"{len(L['seeds'])}", scr,
                         f"{S['runs']} ({', '.join(f'{x:,}' for x in S['steps_by_seed'])} steps)" if S["runs"] else "0",
                         fmt(S.get("best_mean_return"), 4), ratio])
    doc.add(table(["task", "LUMOS method", "source return", "95 % bar", "LUMOS samples", "LUMOS seeds",
                   "scratch PPO samples", "scratch runs (steps run)", "PPO best seed-mean", "ratio"], rows))
    for sub, _, d in plans:
        doc.add(f"File `docs/results/{sub}/summary.json`. Command: `python sim_bridge/scripts/{d['command']}`.")
    doc.add("Scratch curves: "
            "`bash sim_bridge/scripts/scratch_all.sh OUTDIR MINUTES` (repeat to continue), then each "
            "`OUTDIR/<task>-s<seed>/curve.json` copied to `docs/results/sample_efficiency/scratch/<task>-s<seed>/`; "
            "their machine and commands are in each curve's `invocations`.")
    tasks: list[str] = []
    for _, _, d in plans:
        tasks += [t for t in d["tasks"] if t not in tasks]
    for task in tasks:
        doc.add(f"### {task}")
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        first = None
        for k, (sub, label, d) in enumerate(plans):
            r = d["tasks"].get(task)
            if r is None:
                continue
            first = first or r
            lc = r["lumos"]["curve"]
            recs = se.load_lumos(doc.results / sub / task)
            if recs:
                cmd = recs[0]["commands"]["calibrate"]
                flag = f" --ridge {recs[0]['ridge_flag']}" if recs[0].get("ridge_flag", "0") != "0" else ""
                flag += f" --weights {recs[0]['weights']}" if recs[0].get("weights", "uniform") != "uniform" else ""
                if recs[0].get("actions", "random") != "random":
                    flag += f" --actions {recs[0]['actions']}"
                if recs[0].get("design"):
                    flag += f" --design-criterion {recs[0]['design']['criterion']} --design-budget {recs[0]['design']['budget_rollouts']}"
                # A sweep over other budgets than the preset's names them, so its command reproduces them.
                ran = sorted({q["rollouts"] for q in recs if "rollouts" in q})
                if ran and ran != sorted(se.PRESETS.get(task, {}).get("rollouts", ran)):
                    flag += " --rollouts " + " ".join(map(str, ran))
                if recs[0]["method"] == "mlp":
                    # The sweep's MLP flags, read back from the recorded calibrate command.
                    t = shlex.split(cmd)
                    i = t.index("--device")
                    more = shlex.join(t[i + 2:])
                    flag += f" --mlp --mlp-epochs {t[t.index('--epochs') + 1]} --mlp-device {t[i + 1]}"
                    flag += f" --mlp-args {shlex.quote(more)}" if more else ""
                doc.add(f"Per budget (LUMOS {recs[0]['method']}{label}; one record per seed in "
                        f"`docs/results/{sub}/{task}/`; e.g. `{cmd}` then `{recs[0]['commands']['deploy']}`; machine: "
                        f"{recs[0]['machine']['cpu']}, {recs[0]['machine']['cores']} cores, "
                        f"load {recs[0]['machine']['load_avg_1m']:.1f}). Sweep: `python sim_bridge/scripts/"
                        f"sample_efficiency.py run --task {task}{flag} --out docs/results/{sub}`.")
            doc.add(table(["target samples", "seeds", "lifted return (seed mean)", "min", "max", "lifted / source"],
                          [[f"{p['samples']:,}", str(len(p["seeds"])), fmt(p["lifted_mean"], 4), fmt(p["lifted_min"], 4),
                            fmt(p["lifted_max"], 4), f"{p['ratio_mean']:.3f}"] for p in lc]))
            if recs and lc and r["source_return"]:
                top = lc[-1]["samples"]
                eps = [x for q in recs if q["target_samples"] == top for x in q["lifted_returns"]]
                low = sum(x < 0.5 * r["source_return"] for x in eps)
                errs = [q["calibrate"]["undo_error_max"] for q in recs if q["target_samples"] == top]
                errs = [e for e in errs if e is not None]
                doc.add(f"At the largest budget ({top:,} samples) {low} of {len(eps)} lifted episodes score below half "
                        f"the source return" + (f"; ‖Û−U*‖_max there: {', '.join(fmt(e) for e in errs)}." if errs else "."))
            if lc:
                xs = [p["samples"] for p in lc]
                ax.errorbar(xs, [p["lifted_mean"] for p in lc],
                            yerr=[[p["lifted_mean"] - p["lifted_min"] for p in lc],
                                  [p["lifted_max"] - p["lifted_mean"] for p in lc]],
                            fmt="o-", color=f"C{0 if k == 0 else k + 1}", capsize=3,
                            label=f"π_S∘Û, LUMOS ({r['lumos']['method']}{label})")
        r = first
        raw = load(doc.results, f"deploy/paper-budget-{task}.json")
        raw_row = next((x for x in (raw or {}).get("rows", []) if x["row"] == "raw"), None)
        src_row = next((x for x in (raw or {}).get("rows", []) if x["row"] == "source"), None)
        if raw_row and src_row:
            doc.add(f"Without any undo map, π_S fed the raw target observations scores {raw_row['return_mean']:.1f} "
                    f"({raw_row['return_mean'] / src_row['return_mean']:.2f} of the source; "
                    f"`docs/results/deploy/paper-budget-{task}.json`): the floor a map must beat on this task.")
        sc = r["scratch"]["curve"]
        matched = matched_budgets(plans, task, sc)
        if matched:
            doc.add("Matched budgets, PPO from scratch: " + "; ".join(matched) + ".")
        sc_log = [p for p in sc if p["steps"] > 0]  # the step-0 evaluation has no place on a log axis
        if sc_log:
            xs = [p["steps"] for p in sc_log]
            n = r["scratch"]["runs"]
            ax.plot(xs, [p["return_mean"] for p in sc_log], "-", color="C1",
                    label=f"PPO from scratch ({n} seed{'s' if n != 1 else ''})")
            ax.fill_between(xs, [p["return_min"] for p in sc_log], [p["return_max"] for p in sc_log], color="C1", alpha=0.2)
        if r["source_return"] is not None:
            ax.axhline(r["source_return"], color="0.4", lw=1, label="π_S on source")
            ax.axhline(r["threshold"], color="0.4", lw=1, ls="--", label="95 %")
        ax.set_xscale("log")
        ax.set_xlabel("target samples (env steps)")
        ax.set_ylabel("average return on the target")
        ax.set_title(task)
        ax.legend(fontsize=8, loc="lower right")
        doc.figure(fig, f"sample_efficiency_{task}.png", f"sample efficiency {task}")


def action_sequences(doc: Doc) -> None:
    doc.add("## 6. Action sequences: source-anchored vs random (Fig. 7)")
    # calibration reports; `<name>.deploy.json` beside one is its `lumos deploy --json`
    files = sorted(f for f in glob.glob(str(doc.results / "source_anchored" / "*.json")) if not f.endswith(".deploy.json"))
    if not files:
        doc.missing("source_anchored/<task>*.json", "lumos calibrate --actions source ... --json")
        return
    rows = []
    for f in files:
        r = json.loads(Path(f).read_text())
        dep = Path(f[: -len(".json")] + ".deploy.json")
        ratio = json.loads(dep.read_text()).get("ratio_lifted_over_source") if dep.exists() else None
        rows.append([r["task"], r["actions"], str(r["seed"]), f"{r['target_samples']:,}", str(r["horizon"]),
                     fmt(r["undo_error_max"]), fmt(r["lambda_min"]), fmt(r["condition_number"]),
                     "" if ratio is None else fmt(ratio)])
    doc.add(table(["task", "actions", "seed", "target samples", "H", "‖Û−U*‖_max", "λ_min(Σ)", "cond(Σ)",
                   "deploy (b)/(a)"], rows))
    doc.add("Files `docs/results/source_anchored/`. Commands: rotated-swimmer `lumos calibrate --task rotated-swimmer "
            "--actions source|random --rollouts 1000 --source-rollouts 5000 --horizon 40 --seed S --json` "
            "(docs/CALIBRATION.md); rotated-ant (the paper's Fig. 7 LUMOS-LIN task, at its budget) `lumos calibrate "
            "--task rotated-ant --actions source|random --rollouts 5000 --seed S --sims 1 --out MAP --json`, then "
            "`lumos deploy --task rotated-ant --undo MAP --episodes 10 --worlds 10 --seed 0 --wait polite --rows "
            "source,lifted --json` (`<name>.deploy.json`; `bash docs/results/source_anchored/run_fig7.sh`). Machine: the "
            "project's 2-core VM.")
    # LUMOS (MLP) on PolarHalfCheetah: 5-member residual ensembles, 400 epochs, 85,000 target samples.
    mlp = doc.results / "mlp" / "ensemble_s5"
    rows = []
    for tag in ("ens5_s{s}", "src_ens5_e400_s{s}"):  # random, then source-anchored sequences
        for seed in range(3):
            stem = mlp / f"polar-halfcheetah_{tag.format(s=seed)}"
            rep, dep = stem.with_name(stem.name + ".report.json"), stem.with_name(stem.name + ".deploy700k.json")
            if not (rep.exists() and dep.exists()):
                continue
            r, d = json.loads(rep.read_text()), json.loads(dep.read_text())
            rows.append(["polar-halfcheetah (LUMOS)", r["actions"], str(r["seed"]), f"{r['target_samples']:,}", str(r["horizon"]),
                         fmt(r["verification"]["relative_rms"]), fmt(d["ratio_lifted_over_source"])])
    if rows:
        doc.add(table(["task", "actions", "seed", "target samples", "H", "verification rel. RMS", "deploy (b)/(a)"], rows))
        doc.add("Files `docs/results/mlp/ensemble_s5/polar-halfcheetah_{ens5,src_ens5_e400}_s<S>.{report,deploy700k}.json`. "
                "Commands: `bash docs/results/mlp/ensemble_s5/run_ens.sh 5 400` (random sequences: retrained from the "
                "paper-budget checkpoints of `--actions random`, 500 sequences x 10 rollouts x 17 steps) and "
                "`ACTIONS=source bash docs/results/mlp/ensemble_s5/run_ens.sh 5 400` (source-anchored, the same budget); "
                "each then `lumos deploy --task polar-halfcheetah --undo MAP --episodes 10 --worlds 10 --wait polite`.")


def mlp_run_notes(r: dict) -> str:
    """", fast loss" and ", CUDA" for an MLP report that ran so (the tables' method column)."""
    return (", fast loss" if r.get("fast_loss") else "") + (", CUDA" if str(r.get("device", "")).startswith("cuda") else "")


def lumos_polar(doc: Doc) -> None:
    doc.add("## 8. LUMOS on PolarHalfCheetah at the paper's budget: the branch's inputs and outputs, debiased and weighted losses")
    # by run (the tag between the task and the seed), then seed; session 12's runs, then session 13's
    reports = [f for sub in ("branch_s12", "weights_s13", "gpu_s20")
               for f in sorted(glob.glob(str(doc.results / "mlp" / sub / "polar-halfcheetah_*_s[0-9].report.json")),
                               key=lambda f: f.rsplit("_s", 1))]
    if not reports:
        doc.missing("mlp/branch_s12/polar-halfcheetah_<TAG>_s<S>.report.json", "bash docs/results/mlp/branch_s12/run.sh TAG SEEDS FLAGS")
        return
    rows, by_tag, by_tag100 = [], {}, {}
    # The session-5 maps (all inputs), redeployed on the same three deploy seeds.
    base = doc.results / "mlp" / "ensemble_s5"
    before = [str(base / f"polar-halfcheetah_ens5_s{k}.report.json") for k in range(3)]
    for f in before + reports:
        stem = f[: -len(".report.json")]
        first = Path(f"{stem}.deploy700k.json") if f in before else Path(f"{stem}.deploy_ds0.json")
        deps = [first] + [Path(f"{stem}.deploy_ds{k}.json") for k in (1, 2)]
        if not all(p.exists() for p in deps):
            continue
        r = json.loads(Path(f).read_text())
        ratios, low = deploy_scores([json.loads(p.read_text()) for p in deps])
        more = deploy_means(stem, range(3, 10))  # deploy seeds 3-9 where they were run (session 21)
        tag = Path(stem).name[len("polar-halfcheetah_"):].rsplit("_s", 1)[0]
        if f in before:
            tag = "session 5 (all inputs)"
        flags = (f"{r['sequences']} x {r['rollouts']}" + (", debiased" if r.get("debias") else "")
                 + (", noise weights" if (r.get("loss_weights") or {}).get("mode") == "noise" else "") + mlp_run_notes(r))
        inputs = (r.get("branch_inputs") or {}).get("inputs")
        outputs = r.get("branch_outputs")  # a plain list in the first (out1112) reports, later {mode, outputs, ...}
        outputs = outputs.get("outputs") if isinstance(outputs, dict) else outputs
        rows.append([tag, flags, str(r["seed"]), f"{r['target_samples']:,}", "all" if inputs is None else str(inputs),
                     "all" if outputs is None else str(outputs),
                     fmt(r["verification"]["relative_rms"]), " / ".join(fmt(x) for x in ratios), fmt(sum(ratios) / 3), f"{low} / 30",
                     "-" if more is None else fmt((sum(ratios) + sum(more[0])) / 10),
                     "-" if more is None else f"{low + more[1]} / 100"])
        by_tag.setdefault(tag, []).append(sum(ratios) / 3)
        if more is not None:
            by_tag100.setdefault(tag, []).append((sum(ratios) + sum(more[0])) / 10)
    doc.add(table(["run", "sequences x rollouts", "seed", "target samples", "branch inputs", "branch outputs", "verification rel. RMS",
                   "(b)/(a) at deploy seeds 0 / 1 / 2", "mean", "episodes below half the source",
                   "mean over deploy seeds 0-9 (100 episodes)", "below half, 100 episodes"], rows))
    doc.add("Per run, the mean over seeds of the per-seed means: "
            + "; ".join(f"{t} {fmt(sum(v) / len(v))} ({len(v)} seed{'s' * (len(v) > 1)}, lowest {fmt(min(v))})" for t, v in by_tag.items()) + ".")
    if by_tag100:
        doc.add("The same on 100 episodes (deploy seeds 3-9 added in session 21 with `DEPLOY_SEEDS=\"3 4 5 6 7 8 9\" bash "
                "docs/results/mlp/deploy_seeds.sh polar-halfcheetah STEM`, for the maps that have them): "
                + "; ".join(f"{t} {fmt(sum(v) / len(v))} (lowest {fmt(min(v))})" for t, v in by_tag100.items()) + ".")
    doc.add("Files `docs/results/mlp/branch_s12/polar-halfcheetah_<run>_s<S>.{report,deploy_ds0,deploy_ds1,deploy_ds2}.json` and `.map.json.gz` (gzip, see DECISIONS.md session 19). "
            "Command: `bash docs/results/mlp/branch_s12/run.sh auto \"0 1 2\" --branch-inputs auto` (and `auto_debias ... "
            "--branch-inputs auto --debias`; `auto_debias_1000x5 ... --sequences 1000 --rollouts 5 --branch-inputs auto --debias`): "
            "`lumos calibrate --task polar-halfcheetah --method mlp --seed S --epochs 400 --final-epochs 400 --ensemble 5 "
            "--batch-sequences 25 --device cpu FLAGS`, then `lumos deploy --task polar-halfcheetah --undo MAP --episodes 10 "
            "--worlds 10 --seed D --wait polite` for D = 0, 1, 2 (the shipped 700k HalfCheetah policy). Machine: the project's "
            "2-core VM. The session-5 rows are `docs/results/mlp/ensemble_s5/polar-halfcheetah_ens5_s<S>.map.json.gz` (5 members, all "
            "inputs), deploy seed 0 from section 6 (`.deploy700k.json`), seeds 1 and 2 redeployed with the same command (`.deploy_ds<D>.json`).")
    doc.add("Session 13's runs are in `docs/results/mlp/weights_s13/`, from the same script with "
            "`OUT_DIR=docs/results/mlp/weights_s13`: `auto_noise` with `--branch-inputs auto --loss-weights noise`, "
            "`out1112` with `--branch-inputs 11,12 --branch-outputs 11,12` (a fixed list, an experiment that uses the "
            "task's known polar pair), `auto_out` with `--branch-inputs auto --branch-outputs auto` (chosen from the data; "
            "`auto_out_1000x5` adds `--sequences 1000 --rollouts 5`) and `auto_out_m1` with `--branch-inputs auto "
            "--branch-outputs auto --branch-margin 1` (`auto_out_m1_1000x5` the same with 1000 x 5). Runs with fewer than "
            "three seeds were stopped to free the cores (docs/MLP.md, session 13).")
    doc.add("Session 20's `auto_out_m1_gpu` seed 3 is in `docs/results/mlp/gpu_s20/`: the same recipe on the GPU machine "
            "(one H100, 16 cores; `machine.txt`) with `--device cuda --sims 8 --fast-loss --train-parallel 4`, from "
            "`CAL_S=280 EXTRA=\"--fast-loss --train-parallel 4\" bash runtime/mlp/scripts/polar_halfcheetah_gpu.sh \"3\"` "
            "(payload `.gpu/` as the script's header says), deployed there with the same `lumos deploy` command.")


def read_deploys(paths: list[Path]) -> list[dict] | None:
    """The `lumos deploy --json` outputs at `paths`; None while one is missing or empty."""
    if not all(p.exists() and p.stat().st_size > 0 for p in paths):
        return None
    return [json.loads(p.read_text()) for p in paths]


def deploy_scores(ds: list[dict]) -> tuple[list[float], int]:
    """(b)/(a) of each deploy and the lifted episodes below half the source's mean return, summed over them."""
    ratios = [x["ratio_lifted_over_source"] for x in ds]
    low = sum(v < 0.5 * x["rows"][0]["return_mean"] for x in ds for v in x["rows"][1]["returns"])
    return ratios, low


def deploy_means(stem: str, seeds: range = range(3)) -> tuple[list[float], int] | None:
    """`deploy_scores` of a map's STEM.deploy_ds<D>.json for D in seeds (10 episodes each); None while one is missing."""
    ds = read_deploys([Path(f"{stem}.deploy_ds{k}.json") for k in seeds])
    return None if ds is None else deploy_scores(ds)


def polar_seed_spread(doc: Doc) -> None:
    doc.add("## 10. PolarHalfCheetah over many calibration seeds: the recipe's spread, and 100 source rollouts")
    mlp = doc.results / "mlp"
    # arm -> (machine, [(seed, stem)]): the session-13 recipe with the paper's 10 source rollouts per sequence,
    # and the same with 100 (free samples), on the VM (exact loss) and on the GPU machine (fast loss, CUDA).
    def seeded(tag: str) -> list[tuple[int, str]]:
        """(seed, stem) of the session-21 device runs polar-halfcheetah_<tag>_s<S>."""
        return [(int(f.rsplit("_s", 1)[1].split(".")[0]), f[: -len(".report.json")])
                for f in glob.glob(str(mlp / "gpu_s21" / f"polar-halfcheetah_{tag}_s[0-9]*.report.json"))]

    arms = {
        ("GPU", 10): [(3, mlp / "gpu_s20" / "polar-halfcheetah_auto_out_m1_gpu_s3")] + seeded("m1fl"),
        ("GPU", 100): seeded("m1fl_src100"),
        ("VM", 10): [(k, mlp / "weights_s13" / f"polar-halfcheetah_auto_out_m1_s{k}") for k in range(3)],
        ("VM", 100): [(k, mlp / "source100_s21" / f"polar-halfcheetah_auto_out_m1_src100_s{k}") for k in range(3)],
    }
    means: dict[tuple[str, int], dict[int, float]] = {}  # (machine, source rollouts) -> seed -> mean ratio, 30 episodes
    means100: dict[tuple[str, int], dict[int, float]] = {}  # the same over deploy seeds 0-9 (100 episodes)
    rows = []
    for (machine, src), runs in arms.items():
        for seed, stem in sorted((k, str(f)) for k, f in runs):
            if not Path(f"{stem}.report.json").exists():
                continue
            # deploy seeds 0-9 (100 episodes) where they were run; their first three are the 30-episode score
            ds10 = read_deploys([Path(f"{stem}.deploy_ds{k}.json") for k in range(10)])
            ds = ds10[:3] if ds10 else read_deploys([Path(f"{stem}.deploy_ds{k}.json") for k in range(3)])
            if ds is None:
                continue
            ratios, low = deploy_scores(ds)
            more = None if ds10 is None else deploy_scores(ds10)
            r = json.loads(Path(f"{stem}.report.json").read_text())
            bi = (r.get("branch_inputs") or {}).get("inputs")
            bo = (r.get("branch_outputs") or {}).get("outputs")
            means.setdefault((machine, src), {})[seed] = sum(ratios) / 3
            if more is not None:
                means100.setdefault((machine, src), {})[seed] = sum(more[0]) / 10
            rows.append([machine + mlp_run_notes(r), str(r["source_rollouts"]), str(seed), f"{r['target_samples']:,}",
                         f"{r['source_samples']:,}", f"{'all' if bi is None else bi} / {'all' if bo is None else bo}",
                         fmt(r["verification"]["relative_rms"]), fmt(r["holdout_loss"], 4),
                         " / ".join(fmt(x) for x in ratios), fmt(sum(ratios) / 3), f"{low} / 30",
                         "-" if more is None else fmt(sum(more[0]) / 10), "-" if more is None else f"{more[1]} / 100"])
    if not rows:
        doc.missing("mlp/gpu_s21/polar-halfcheetah_m1fl_s<S>.report.json",
                    'bash runtime/mlp/scripts/polar_halfcheetah_gpu_ab.sh "m1fl:SEEDS:--fast-loss --train-parallel 4"')
        return
    doc.add(table(["machine", "source rollouts per sequence", "seed", "target samples", "source samples",
                   "branch inputs / outputs", "verification rel. RMS", "held-out loss", "(b)/(a) at deploy seeds 0 / 1 / 2",
                   "mean", "episodes below half the source", "mean over deploy seeds 0-9 (100 episodes)",
                   "below half, 100 episodes"], rows))
    for episodes, m_ in ((30, means), (100, means100)):
        lines = []
        for (machine, src), by_seed in m_.items():
            v = list(by_seed.values())
            lines.append(f"{machine}, {src} source rollouts: mean {fmt(sum(v) / len(v))} over {len(v)} seeds, lowest {fmt(min(v))}, "
                         f"highest {fmt(max(v))}, {sum(x >= 0.9 for x in v)} of {len(v)} at or above 0.9")
        for machine in ("GPU", "VM"):
            a, b = m_.get((machine, 10), {}), m_.get((machine, 100), {})
            common = sorted(set(a) & set(b))
            if len(common) > 1:
                m, se_ = mean_se([b[k] - a[k] for k in common])
                lines.append(f"{machine}, 100 minus 10 source rollouts on the same {len(common)} seeds: {m:+.3f} "
                             f"(standard error {se_:.3f})")
        if lines:
            doc.add(f"Per arm, each map scored on {episodes} episodes: " + "; ".join(lines) + ".")
    fig, ax = plt.subplots(figsize=(6, 3))
    shown = means100 or means
    for i, ((machine, src), by_seed) in enumerate(shown.items()):
        v = list(by_seed.values())
        ax.scatter([i] * len(v), v, alpha=0.7)
        ax.hlines(sum(v) / len(v), i - 0.25, i + 0.25, colors="k")
    ax.axhline(0.9, ls="--", c="grey", lw=1)
    ax.set_xticks(range(len(shown)), [f"{m}, {s} src" for m, s in shown])
    ax.set_ylabel(f"(b)/(a), {100 if means100 else 30} episodes")
    ax.set_title("PolarHalfCheetah LUMOS, 85,000 target samples: one point per calibration seed")
    doc.figure(fig, "polar_halfcheetah_seed_spread.png", "PolarHalfCheetah per-seed return ratios")
    doc.add("Files `docs/results/mlp/gpu_s21/polar-halfcheetah_{m1fl,m1fl_src100}_s<S>.{report,deploy_ds<D>}.json` and `.map.json.gz` "
            "(the device run wrote deploy seeds 0-2 as one `.deploys.json` keyed by deploy seed, split into the three files "
            "unchanged before the commit; the script now writes them so), `machine.txt` (one H100, "
            "16 cores) and `gpu_util.csv`; the GPU rows with 10 source rollouts add session 20's seed 3 "
            "(`docs/results/mlp/gpu_s20/`, the same flags). Commands (session 21, four device calls of 4-6 arms at once "
            "on the one GPU): `CAL_S=560 bash runtime/mlp/scripts/polar_halfcheetah_gpu_ab.sh \"m1fl:S:--fast-loss "
            "--train-parallel 4\" \"m1fl_src100:S:--fast-loss --train-parallel 4 --source-rollouts 100\" ...`, i.e. "
            "`lumos calibrate --task polar-halfcheetah --method mlp --seed S --sims 8 --device cuda --ensemble 5 --branch-inputs "
            "auto --branch-outputs auto --branch-margin 1 --epochs 400 --final-epochs 400 --batch-sequences 25 --fast-loss "
            "--train-parallel 4 [--source-rollouts 100]`, then `lumos deploy --task polar-halfcheetah --undo MAP --episodes 10 "
            "--worlds 10 --seed D --wait polite` for D = 0, 1, 2 on the same machine. Deploy seeds 3-9 of every map ran on the VM "
            "(a map deploys on the VM exactly as on the GPU machine, DECISIONS.md session 20): `DEPLOY_SEEDS=\"3 4 5 6 7 8 9\" bash "
            "docs/results/mlp/deploy_seeds.sh polar-halfcheetah STEM`. The VM rows (2 cores, exact loss) are "
            "section 8's `auto_out_m1` and `OUT_DIR=docs/results/mlp/source100_s21 bash docs/results/mlp/branch_s12/run.sh "
            "auto_out_m1_src100 \"0 1 2\" --branch-inputs auto --branch-outputs auto --branch-margin 1 --source-rollouts 100`.")


def polar_ant(doc: Doc) -> None:
    doc.add("## 9. PolarAnt: LUMOS against LUMOS-LIN at the paper's budget")
    d = doc.results / "mlp" / "polar_ant_s17"
    reports = sorted(glob.glob(str(d / "polar-ant_*_s[0-9].report.json")))
    rows = []
    by_run: dict[str, list[float]] = {}  # run -> each seed's mean ratio
    for f in reports:
        stem = f[: -len(".report.json")]
        ds = read_deploys([Path(f"{stem}.deploy_ds{k}.json") for k in range(3)])
        if ds is None:
            continue
        r = json.loads(Path(f).read_text())
        ratios, low = deploy_scores(ds)
        raw = [x["rows"][2]["return_mean"] / x["rows"][0]["return_mean"] for x in ds]
        tag = Path(stem).name[len("polar-ant_"):].rsplit("_s", 1)[0]
        if r["method"] == "lin":
            ridge = f"ridge from the twin: {fmt(r['ridge'])}" if r.get("twin") else f"ridge {fmt(r['ridge'])}"
            what = "LUMOS-LIN, " + ("default fit" if r["weights"] == "uniform" and not r.get("twin") else f"{r['weights']} weights, {ridge}")
            branch, verif = "-", "-"
        else:
            what = f"LUMOS, {r['ensemble']} members" + mlp_run_notes(r)
            bi = (r.get("branch_inputs") or {}).get("inputs")
            bo = (r.get("branch_outputs") or {}).get("outputs")
            branch = f"{'all' if bi is None else bi} / {'all' if bo is None else bo}"
            verif = fmt(r["verification"]["relative_rms"])
        rows.append([tag, what, str(r["seed"]), f"{r['target_samples']:,}", branch, verif,
                     " / ".join(fmt(x) for x in ratios), fmt(sum(ratios) / 3), fmt(sum(raw) / 3), f"{low} / 30"])
        by_run.setdefault(tag, []).append(sum(ratios) / 3)
    if not rows:
        doc.missing("mlp/polar_ant_s17/polar-ant_<TAG>_s<S>.report.json", "bash docs/results/mlp/polar_ant_s17/run.sh TAG SEEDS")
        return
    doc.add(table(["run", "method", "seed", "target samples", "branch inputs / outputs", "verification rel. RMS",
                   "(b)/(a) at deploy seeds 0 / 1 / 2", "mean", "no undo (c)/(a), mean", "episodes below half the source"], rows))
    for tag, means in by_run.items():
        if len(means) > 1:
            doc.add(f"Run `{tag}` over its {len(means)} calibration seeds: mean ratio {fmt(sum(means) / len(means))}, "
                    f"lowest seed {fmt(min(means))} (issue 5's bar: 0.9 on every seed).")
    if "recipe" in by_run and "gpu" in by_run:
        lumos = by_run["recipe"] + by_run["gpu"]
        doc.add(f"The recipe on both machines (`recipe` and `gpu`, {len(lumos)} calibration seeds): mean ratio "
                f"{fmt(sum(lumos) / len(lumos))}, lowest seed {fmt(min(lumos))}.")
    doc.add("Files `docs/results/mlp/polar_ant_s17/polar-ant_<run>_s<S>.{report,deploy_ds0,deploy_ds1,deploy_ds2}.json` with `.map.json.gz` for the LUMOS maps and `.map.json` for the LIN ones. "
            "Commands: `bash docs/results/mlp/polar_ant_s17/run.sh recipe \"0\"` (LUMOS: `lumos calibrate --task polar-ant "
            "--method mlp --seed S --epochs 400 --final-epochs 400 --ensemble 5 --batch-sequences 25 --device cpu --train-threads T "
            "--head-threads H --train-parallel P --fast-loss --branch-inputs auto --branch-outputs auto --branch-margin 1 --checkpoint CK`, with "
            "`--resume CK` under `RESUME=1`; seed 0 trained its head network at T = 2, P = 1 to epoch 372, was stopped, and was "
            "resumed with `THREADS=1 PARALLEL=2 RESUME=1`, which trained everything after; seed 1 (session 19) sampled at T = 1, "
            "was stopped 20 min later and resumed from its post-sampling checkpoint with `THREADS=1 HEAD_THREADS=2 PARALLEL=2 "
            "RESUME=1` (head network at 2 threads, everything after at 1 x 2); seed 2 (session 20) ran with `THREADS=1 "
            "HEAD_THREADS=2 PARALLEL=2`, was stopped during its output search and resumed with `RESUME=1` on a binary with the "
            "closed-form extrapolation slope (DECISIONS.md session 20), restoring its 10 finished candidates; P never changes a "
            "map, T and H may in the last digits) and `bash docs/results/mlp/polar_ant_s17/lin.sh "
            "\"0\"` (LUMOS-LIN on the same plan, 500 random sequences x 10 target rollouts x H = 105, 3 source rollouts per "
            "sequence, with the default fit and with `--weights noise --ridge twin`); each map then `lumos deploy --task polar-ant "
            "--undo MAP --episodes 10 --worlds 10 --seed D --wait polite` for D = 0, 1, 2 (the shipped Ant policy). Machine: the "
            "project's 2-core VM. Run `gpu` (session 20, seeds 3 and 4) is the same recipe on the GPU machine (one H100, 16 cores) "
            "with `--device cuda --sims 8 --train-parallel 4`, from `CAL_S=440 bash runtime/mlp/scripts/polar_ant_gpu.sh \"S\" 400` "
            "(payload `.gpu/` as the script's header says), deployed there with the same `lumos deploy` command.")


def design_seeds(doc: Doc) -> None:
    doc.add("## 11. Designed against the paper's action sequences over many calibration seeds (issue 9)")
    files = sorted(glob.glob(str(doc.results / "design_seeds" / "*" / "summary.json")))
    if not files:
        doc.missing("design_seeds/<task>/summary.json", "bash docs/results/design/run_design_seeds.sh TASK H SEQ "
                    "\"DESIGN R\" \"RANDOM R\" \"SEEDS\" docs/results/design_seeds/TASK, then python3 "
                    "docs/results/design/seeds_table.py docs/results/design_seeds/TASK --json .../summary.json")
        return
    doc.add("LUMOS-LIN with one fit for every choice of a task; the choices differ only in the action sequences: "
            "`--actions design` (searched on the source only) against `--actions random` and `--actions source` (the "
            "paper's two choices); each task's line `Calibration` gives the flags. Every map of a task is deployed on "
            "the same episodes (10 worlds, deploy seed 0); a map's ratio is its lifted return over π_S's on the source on those "
            "initial states. A cell is the mean over calibration seeds ± its standard error, with how many seeds reach "
            "95 %. Samples to 95 %: the first budget whose mean reaches 0.95; the bootstrap resamples calibration "
            "seeds (every choice on the same resample) and counts how often the design needs at least 2x fewer "
            "target samples than the better paper choice.")
    fig, axes = plt.subplots(1, len(files), figsize=(5.2 * len(files), 3.4), squeeze=False)
    for ax, f in zip(axes[0], files):
        s = json.loads(Path(f).read_text())
        task = Path(f).parent.name
        names = [n for n in s["crossing"]]
        rows = []
        for b in s["budgets"]:
            row = [f"{b['target_samples']:,}"]
            for n in names:
                c = b.get(n)
                row += ([f"{c['mean']:.3f} ± {c['se']:.3f} ({c['at_bar']} of {c['seeds']})", fmt(c["median_error"])]
                        if c else ["not run", ""])
            row += [f"{b[k]['mean']:+.3f} ± {b[k]['se']:.3f}" if k in b else "" for k in
                    (f"difference_{n}" for n in names[1:])]
            rows.append(row)
        doc.add(f"### {task}")
        doc.add(f"{len(s['seeds'])} calibration seeds, {s['episodes']} deploy episodes per map, π_S's source return "
                f"{s['source_return']:.1f}. Calibration: " + "; ".join(f"{n}: `{p}`" for n, p in s["protocol"].items()) + ".")
        head = ["target samples"]
        for n in names:
            head += [f"{n} (≥ 0.95)", "median ‖Û−U*‖"]
        head += [f"design − {n}" for n in names[1:]]
        doc.add(table(head, rows))
        cross = ", ".join(f"{n} {v:,}" if v else f"{n} not on the grid" for n, v in s["crossing"].items())
        bs = s.get("bootstrap")
        doc.add(f"Samples to 95 % of the source return: {cross}." + (
            f" Bootstrap over {len(bs['seeds'])} calibration seeds ({bs['resamples']} resamples): the design needs ≥ 2x "
            f"fewer target samples than the better paper choice in {bs['share_ge_2x']:.0%} of them, fewer in "
            f"{bs['share_fewer']:.0%}." if bs else ""))
        for n in names:
            pts = [(b["target_samples"], b[n]) for b in s["budgets"] if n in b]
            colour = {"design": "C0", "random": "C1", "source": "C2"}[n.split("-")[0]]  # one colour per choice in every panel
            ax.errorbar([x for x, _ in pts], [c["mean"] for _, c in pts], yerr=[c["se"] for _, c in pts], fmt="o-",
                        capsize=3, color=colour, label=n)
        ax.axhline(s["bar"], color="0.4", lw=1, ls="--", label="95 %")
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # minor labels overlap on a short log axis
        ax.set_xlabel("target samples")
        ax.set_ylabel("return ratio π_S∘Û / π_S")
        ax.set_title(f"{task} ({s['episodes']} episodes per map)")
        ax.legend(fontsize=8, loc="lower right")
    doc.figure(fig, "design_seeds.png", "designed against the paper's sequences, mean over calibration seeds")
    doc.add("Files `docs/results/design_seeds/<task>/` (`<choice>-r<R>-s<seed>.{calibrate,deploy}.json`, "
            "`source.deploy.json`, `summary.json`, `machine.txt`, and `maps.tgz` where the maps are small). Commands (session 22, on the GPU machine's "
            "16 CPU cores, 14 jobs at a time): `bash docs/results/design/design_seeds_gpu.sh SECONDS rotated-halfcheetah 90 2 "
            "\"10 25 50 100\" \"10 25 50 100 250\" \"0 ... 15\"` and `... fusion-halfcheetah 171 2 \"5 10 25 50\" \"5 10 25 50 "
            "100\" ...` (source-anchored rows: `SOURCE_R=\"R ...\"`), which run `run_design_seeds.sh`: `lumos calibrate --task T "
            "--actions A --rollouts R --source-rollouts 2000 --horizon H --sequences 2 --seed S --weights noise "
            "[--design-budget 2048 --design-criterion snr]`, then `lumos deploy --task T --undo MAP --episodes 100 --worlds 10 "
            "--seed 0 --wait polite --rows lifted` and once `--rows source`; tables from `python3 "
            "docs/results/design/seeds_table.py docs/results/design_seeds/T --json docs/results/design_seeds/T/summary.json`. "
            "RotatedAnt ran on the 2-core VM (sessions 22-23) with the Ants' fit and the design anchored at the policy's "
            "sequence, at two horizons (2 rollouts of H = 53: 106 target samples; 2 and 5 rollouts of H = 106: 212 and "
            "530): `SRC=1000 EXTRA=\"--ridge twin\" DESIGN_EXTRA=\"--design-start source --design-spread 0.02\" "
            "SOURCE_R=R JOBS=2 SUFFIX=-ridgetwin[-h53] bash docs/results/design/run_design_seeds.sh rotated-ant 106|53 1 "
            "\"R\" \"\" \"SEEDS\" "
            "docs/results/design_seeds/rotated-ant` (a name's `-h53` marks the horizon; `seeds_table.py` takes it as "
            "another budget of the same choice).")


def design_polar_ant(doc: Doc) -> None:
    doc.add("## 12. PolarAnt: random, designed and source-anchored sequences below the paper's budget (issue 9, a Polar task)")
    d = doc.results / "design_polar_ant"
    cells: dict[tuple[int, str], dict[int, tuple[float, float]]] = {}  # (target samples, choice) -> seed -> (ratio, verif)
    shapes: dict[int, set[str]] = {}  # target samples -> "sequences x rollouts x H"
    for f in sorted(glob.glob(str(d / "polar-ant_*_s[0-9].report.json"))):
        stem = f[: -len(".report.json")]
        m = deploy_means(stem)
        if m is None:
            continue
        r = json.loads(Path(f).read_text())
        choice = r["actions_file"]["plan"] if r["actions"] == "file" else r["actions"]  # a saved design spent again
        design = r.get("design") or (r.get("actions_file") or {}).get("design") or {}
        if choice == "design" and design.get("start") == "source":
            choice = "design from the policy's sequences"
        ratios, _ = m
        cells.setdefault((r["target_samples"], choice), {})[r["seed"]] = (sum(ratios) / len(ratios), r["verification"]["relative_rms"])
        shapes.setdefault(r["target_samples"], set()).add(f"{r['sequences']} x {r['rollouts']} x {r['horizon']}")
    if not cells:
        doc.missing("design_polar_ant/polar-ant_<TAG>_s<S>.report.json", "bash docs/results/design_polar_ant/run_vm.sh ARM...")
        return
    # The paper's budget: the LUMOS recipe of section 9 (random sequences, 10 rollouts each).
    for run in ("recipe", "gpu"):
        for f in sorted(glob.glob(str(doc.results / "mlp" / "polar_ant_s17" / f"polar-ant_{run}_s[0-9].report.json"))):
            r, m = json.loads(Path(f).read_text()), deploy_means(f[: -len(".report.json")])
            if m is not None:
                cells.setdefault((r["target_samples"], "random"), {})[100 + r["seed"]] = (sum(m[0]) / 3, r["verification"]["relative_rms"])
                shapes.setdefault(r["target_samples"], set()).add(f"{r['sequences']} x {r['rollouts']} x {r['horizon']}")
    choices = ["random", "design", "source", "design from the policy's sequences"]
    rows = []
    first: dict[str, int] = {}  # choice -> the first budget whose mean over 2+ seeds reaches 0.95
    for budget in sorted({b for b, _ in cells}):
        row = [f"{budget:,}", ", ".join(sorted(shapes[budget]))]
        for c in choices:
            got = cells.get((budget, c))
            if not got:
                row += ["", ""]
                continue
            seeds = sorted(got)
            per = " / ".join(fmt(got[k][0]) for k in seeds) + f" (seed{'s' if len(seeds) > 1 else ''} {', '.join(str(k % 100) for k in seeds)})"
            mean, se = mean_se([got[k][0] for k in seeds])
            row += [f"{per}, mean **{mean:.3f} ± {se:.3f}**" if len(seeds) > 1 else per, fmt(sum(got[k][1] for k in seeds) / len(seeds))]
            if len(seeds) > 1 and mean >= 0.95:
                first.setdefault(c, budget)
        rows.append(row)
    head = ["target samples", "sequences x rollouts x H"]
    for c in choices:
        head += [f"{c}: (b)/(a) per calibration seed", "verification rel. RMS"]
    doc.add("LUMOS (the PolarAnt recipe of section 9: 5 members, 400 + 400 epochs, the branch's inputs and outputs chosen from "
            "the data) with the action sequences as the only difference; each map deployed on deploy seeds 0, 1 and 2, 10 "
            "episodes each, a cell is a calibration seed's mean of the three ratios (b)/(a). No undo at all scores 0.69. "
            "Rows at 525,000 are section 9's recipe (random sequences, calibration seeds 0-4).")
    doc.add(table(head, rows))
    doc.add("First budget whose mean over two or more calibration seeds reaches 95 % of the source return: "
            + ", ".join(f"{c} {first[c]:,}" if c in first else f"{c} none measured" for c in choices) + ".")
    pair = "design from the policy's sequences"
    for budget in sorted({b for b, c in cells if c == pair}):
        a, b = cells.get((budget, pair), {}), cells.get((budget, "source"), {})
        common = sorted(set(a) & set(b))
        if len(common) > 1:
            m, se = mean_se([a[k][0] - b[k][0] for k in common])
            doc.add(f"At {budget:,} target samples, the design from the policy's sequences minus source-anchored, paired over "
                    f"calibration seeds {', '.join(map(str, common))}: {m:+.3f} ± {se:.3f}.")
    doc.add("Files `docs/results/design_polar_ant/polar-ant_<tag>_s<S>.{report,deploy_ds0,deploy_ds1,deploy_ds2}.json` (tag "
            "`r<R>_<choice>`: 500 sequences x R rollouts; `q<N>_r1_<choice>` or `q<N>_<choice>`: N sequences x 1 rollout; "
            "`sdesign`: the design from the policy's sequences). Flags per choice: random (none), `--actions source`, "
            "`--actions design --design-criterion snr --design-budget 16N` (a pool of 2N seeded random sequences, 8 source "
            "rollouts each) and `--actions design --design-search pool --design-start source --design-criterion snr "
            "--design-budget 40N` (a pool of 4N policy sequences, and the random plan scored beside them). The `r1`, `r2`, "
            "`q250` arms and `q100` seed 0 of source and design calibrated on the GPU machine (one H100, 16 cores; "
            "`machine_gpu.txt`), 5-6 arms side by side with `--device cuda --sims 2 --train-parallel 2`: `DEPLOY_SEEDS=\"\" "
            "CAL_S=500 bash runtime/mlp/scripts/polar_ant_gpu_ab.sh \"TAG:SEED:FLAGS\" ...`, a second call resuming the arms that "
            "ran past CAL_S. The others calibrated on the 2-core VM with the same recipe on the CPU, `bash "
            "docs/results/design_polar_ant/run_vm.sh \"TAG:SEED:FLAGS\" ...`. Every map was deployed on the VM by "
            "`bash docs/results/mlp/deploy_seeds.sh polar-ant STEM` (a map deploys the same on either machine, section 9).")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", default=str(REPO / "docs" / "results"))
    p.add_argument("--out", default=str(REPO / "docs" / "RESULTS.md"))
    p.add_argument("--plots", default=None, help="default: <results>/plots")
    ns = p.parse_args(argv)
    results, out = Path(ns.results), Path(ns.out)
    doc = Doc(results, Path(ns.plots) if ns.plots else results / "plots", out)
    doc.add("# Results\n\nGenerated by `.venv/bin/python sim_bridge/scripts/make_results.py` from the JSON "
            "files under `docs/results/`; do not edit by hand. Each table names the command that "
            "wrote its file and the machine it ran on. Discussion: docs/BENCHMARKS.md, "
            "docs/CALIBRATION.md, docs/DEPLOY.md, docs/MLP.md.")
    for section in (calibration_throughput, ingest, deploy_latency, fit_time, sample_efficiency, action_sequences,
                    gpu_e2e, lumos_polar, polar_ant, polar_seed_spread, design_seeds, design_polar_ant):
        section(doc)
    out.write_text("\n".join(doc.parts))
    print(f"wrote {out} and {len(list(doc.plots.glob('*.png')))} plots in {doc.plots}")


if __name__ == "__main__":
    main()
