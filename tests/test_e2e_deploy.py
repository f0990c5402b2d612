"""End-to-end deployment: the real `lumos deploy` closed loop — a Python simulator process,
the Rust runtime applying the undo map, the Rust policy process — over real iceoryx2 shared
memory with real MuJoCo physics. Nothing is mocked.

Episodes are cut to a few hundred steps (`--max-episode-steps`) to keep CI short; the
returns of a row are still real returns of the shipped policy.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(os.environ.get("LUMOS_BIN", ROOT / "target/release/lumos"))
PAPER_MAPS = ROOT / "models/maps/paper-budget"


def lumos(*args: str, env: dict | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    if not BIN.exists():
        pytest.fail(f"{BIN} not built (run `make build`)")
    return subprocess.run([str(BIN), *args], capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ, **(env or {})), cwd=ROOT)


def deploy_json(*args: str) -> dict:
    res = lumos("deploy", *args, "--json")
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def one_line_error(res: subprocess.CompletedProcess) -> str:
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    lines = [l for l in res.stderr.splitlines() if l.strip()]
    assert len(lines) == 1, res.stderr
    assert "panicked" not in res.stderr and "Traceback" not in res.stderr
    assert lines[0].startswith("lumos: error: ")
    return lines[0]


def rows(report: dict) -> dict:
    return {r["row"]: r for r in report["rows"]}


def test_lifted_policy_matches_the_source_on_rotated_swimmer(tmp_path):
    # A map fitted here (real calibration, 500 rollouts of 40 steps) drives the source
    # policy on the rotated task: same seeds, so (b) must match (a); (c) feeds raw rotated
    # observations to the policy and must not.
    m = tmp_path / "map.json"
    res = lumos("calibrate", "--task", "rotated-swimmer", "--rollouts", "500", "--source-rollouts",
                "4000", "--horizon", "40", "--out", str(m), "--json")
    assert res.returncode == 0, res.stderr
    r = deploy_json("--task", "rotated-swimmer", "--undo", str(m), "--episodes", "4", "--worlds",
                    "2", "--max-episode-steps", "300")
    by = rows(r)
    assert set(by) == {"source", "lifted", "raw"}
    for row in by.values():
        assert row["episodes"] == 4 and row["lengths"] == [300] * 4
        # every step was timed on both sides, none lost
        assert row["whole_loop"]["count"] == row["steps"] == 600
        assert row["runtime_hop"]["count"] == row["steps"]
        assert 0 < row["runtime_hop"]["p50_us"] <= row["runtime_hop"]["max_us"]
    assert by["source"]["return_mean"] > 50  # the shipped swimmer swims
    assert r["ratio_lifted_over_source"] >= 0.97, r
    assert by["lifted"]["undo"].startswith("linear 8x8")
    assert r["ratio_raw_over_source"] < r["ratio_lifted_over_source"]
    assert r["map_target_samples"] == 500 * 40


def test_polite_mode_and_tch_engine_give_the_same_returns_as_spin_native():
    common = ["--task", "rotated-swimmer", "--undo", str(PAPER_MAPS / "rotated-swimmer.json"),
              "--episodes", "2", "--max-episode-steps", "150", "--rows", "source,lifted"]
    a = deploy_json(*common)
    b = deploy_json(*common, "--wait", "polite", "--engine", "tch")
    assert b["wait"] == "polite" and b["engine"] == "tch"
    for ra, rb in zip(a["rows"], b["rows"]):
        # native and tch actions agree to 1e-5; over 150 steps of chaotic physics the
        # returns may drift a little, but not much.
        assert abs(ra["return_mean"] - rb["return_mean"]) <= 1e-3 * max(1.0, abs(ra["return_mean"])), (ra, rb)


def test_policy_eval_prints_mean_and_std():
    res = lumos("policy", "eval", "--source", "swimmer", "--episodes", "2", "--json")
    assert res.returncode == 0, res.stderr
    r = json.loads(res.stdout)
    assert r["episodes"] == 2 and len(r["returns"]) == 2
    assert r["return_mean"] > 300  # 359 +- 1 over 20 episodes (models/swimmer/metadata.json)
    res = lumos("policy", "eval", "--source", "swimmer", "--episodes", "1")
    assert res.returncode == 0 and "swimmer:" in res.stdout and "±" in res.stdout


def test_a_map_of_another_task_is_refused():
    line = one_line_error(lumos("deploy", "--task", "rotated-halfcheetah", "--undo",
                                str(PAPER_MAPS / "rotated-walker2d.json"), "--episodes", "1"))
    assert "field `task`" in line and "rotated-walker2d" in line and "rotated-halfcheetah" in line


def test_a_map_of_other_dimensions_is_refused(tmp_path):
    m = json.loads((PAPER_MAPS / "rotated-swimmer.json").read_text())
    m["task"] = "fusion-swimmer"  # right name, wrong shape: 8 columns, fusion needs 80
    p = tmp_path / "wrong.json"
    p.write_text(json.dumps(m))
    line = one_line_error(lumos("deploy", "--task", "fusion-swimmer", "--undo", str(p), "--episodes", "1"))
    assert "d_t" in line and "80" in line and "8" in line and str(p) in line


def test_a_missing_or_corrupt_map_is_a_one_line_error(tmp_path):
    line = one_line_error(lumos("deploy", "--task", "rotated-swimmer", "--undo", str(tmp_path / "none.json")))
    assert "none.json" in line
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "lumos-undo-map", "version": 1, "kind": "lin')
    line = one_line_error(lumos("deploy", "--task", "rotated-swimmer", "--undo", str(bad)))
    assert "bad.json" in line


def test_out_of_range_flags_are_refused():
    line = one_line_error(lumos("deploy", "--task", "rotated-swimmer", "--episodes", "0"))
    assert "--episodes" in line
    line = one_line_error(lumos("deploy", "--task", "rotated-swimmer", "--worlds", "0"))
    assert "--worlds" in line


def test_policy_process_death_stops_the_loop_with_a_clear_message():
    # kill -9 the policy process mid-episode: the runtime notices, stops the simulator and
    # exits within a bounded time with one line naming the policy process.
    proc = subprocess.Popen([str(BIN), "deploy", "--task", "rotated-swimmer", "--undo",
                             str(PAPER_MAPS / "rotated-swimmer.json"), "--episodes", "50",
                             "--rows", "lifted"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    victim = None
    deadline = time.monotonic() + 60
    while victim is None and time.monotonic() < deadline:
        out = subprocess.run(["pgrep", "-P", str(proc.pid), "-f", "policy serve"],
                             capture_output=True, text=True).stdout.split()
        victim = int(out[0]) if out else None
        time.sleep(0.05)
    assert victim is not None, "policy process did not start"
    time.sleep(3.0)  # mid-deployment (50 episodes take minutes)
    os.kill(victim, signal.SIGKILL)
    t0 = time.monotonic()
    _, stderr = proc.communicate(timeout=60)
    assert time.monotonic() - t0 < 15, "the loop did not stop in bounded time"
    line = one_line_error(subprocess.CompletedProcess(proc.args, proc.returncode, "", stderr))
    # (mid-episode the line also says where the loop stopped; a slow machine may still be
    # starting the policy when the kill lands, which must fail just as clearly)
    assert "policy process" in line and "SIGKILL" in line
    # nothing left behind: the simulator exited too
    left = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout
    assert not left.strip()


def test_a_users_own_target_deploys_like_a_builtin(tmp_path):
    # The example user target (a transformed HalfCheetah written as a Gymnasium env) through
    # the same two commands: calibrate, then deploy with --target-env/--source.
    env = "lumos_bridge.examples.user_target:make_env"
    m = tmp_path / "user.json"
    res = lumos("calibrate", "--target-env", env, "--source", "halfcheetah", "--rollouts", "300",
                "--source-rollouts", "3000", "--horizon", "60", "--out", str(m), "--json")
    assert res.returncode == 0, res.stderr
    res = lumos("deploy", "--target-env", env, "--source", "halfcheetah", "--undo", str(m),
                "--episodes", "2", "--max-episode-steps", "200", "--rows", "source,lifted", "--json")
    assert res.returncode == 0, res.stderr
    r = json.loads(res.stdout)
    assert r["task"].startswith("user:") and r["ratio_lifted_over_source"] >= 0.9, r


def test_an_mlp_map_deploys_through_the_same_trait(tmp_path):
    # LUMOS (--method mlp) on the affine rotated-swimmer, a small budget; its map file loads
    # in deploy like a linear one (kind "mlp", native SIMD evaluation) and lifts well enough
    # for the source policy.
    m = tmp_path / "mlp.json"
    res = lumos("calibrate", "--task", "rotated-swimmer", "--method", "mlp", "--sequences", "48",
                "--rollouts", "8", "--source-rollouts", "32", "--horizon", "12", "--hidden", "64",
                "--epochs", "1500", "--final-epochs", "1500", "--idle-ms", "0", "--device", "cpu",
                "--out", str(m), "--json")
    assert res.returncode == 0, res.stderr
    r = deploy_json("--task", "rotated-swimmer", "--undo", str(m), "--episodes", "2",
                    "--max-episode-steps", "300", "--rows", "source,lifted")
    lifted = rows(r)["lifted"]
    assert lifted["undo"].startswith("mlp 8->64->8"), lifted["undo"]
    assert r["ratio_lifted_over_source"] >= 0.9, r
