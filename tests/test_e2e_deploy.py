"""End-to-end deployment: the real `lumos deploy` closed loop — a Python simulator process,
the Rust runtime applying the undo map, the Rust policy process — over real iceoryx2 shared
memory with real MuJoCo physics. Nothing is mocked.

Episodes are cut to a few hundred steps (`--max-episode-steps`) to keep CI short; the
returns of a row are still real returns of the shipped policy.
"""

from __future__ import annotations

import gzip
import json
import os
import shutil
import signal
import subprocess
import time

import pytest

from _helpers import BIN, ROOT, lumos, ok_json, one_line_error

PAPER_MAPS = ROOT / "models/maps/paper-budget"


def deploy_json(*args: str) -> dict:
    return ok_json(lumos("deploy", *args, "--json"))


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
    # the ratio's standard error over the paired episodes, as the report's own returns give it
    for row, key in (("lifted", "ratio_lifted_over_source"), ("raw", "ratio_raw_over_source")):
        a, b = by["source"]["returns"], by[row]["returns"]
        ma, ratio = sum(a) / 4, sum(b) / sum(a)
        want = (sum((y - ratio * x) ** 2 for x, y in zip(a, b)) / (4 * 3)) ** 0.5 / abs(ma)
        assert r[key + "_se"] == pytest.approx(want, rel=1e-9, abs=1e-12), (key, r)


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
    # a gzip map cut short names the file and says it does not decompress
    cut = tmp_path / "cut.json.gz"
    cut.write_bytes(gzip.compress((PAPER_MAPS / "rotated-swimmer.json").read_bytes())[:200])
    line = one_line_error(lumos("deploy", "--task", "rotated-swimmer", "--undo", str(cut)))
    assert "cut.json.gz" in line and "gzip data does not decompress" in line, line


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
    # the same two commands: calibrate, then deploy with --target-env/--source. The budget
    # (90k target samples) is what the HalfCheetah policy needs: at 18k the map's relative
    # error is 0.15-0.37 and the shipped policy falls over on some seeds.
    import numpy as np
    from lumos_bridge.examples.user_target import true_undo

    env = "lumos_bridge.examples.user_target:make_env"
    m = tmp_path / "user.json"
    res = lumos("calibrate", "--target-env", env, "--source", "halfcheetah", "--rollouts", "1500",
                "--source-rollouts", "6000", "--horizon", "60", "--out", str(m), "--json")
    assert res.returncode == 0, res.stderr
    # verification only: the fitted map is near the env's hidden permutation with sign flips
    a_true, _ = true_undo()
    a = np.asarray(json.loads(m.read_text())["a"]).reshape(a_true.shape)
    assert np.linalg.norm(a - a_true) / np.linalg.norm(a_true) < 0.3
    res = lumos("deploy", "--target-env", env, "--source", "halfcheetah", "--undo", str(m),
                "--episodes", "4", "--worlds", "2", "--max-episode-steps", "200", "--json")
    assert res.returncode == 0, res.stderr
    r = json.loads(res.stdout)
    assert r["task"].startswith("user:") and r["map_target_samples"] == 1500 * 60
    assert r["ratio_lifted_over_source"] >= 0.8, r
    assert r["ratio_raw_over_source"] < 0.5 * r["ratio_lifted_over_source"], r


def test_an_mlp_map_deploys_through_the_same_trait(tmp_path):
    # LUMOS (--method mlp) on the affine rotated-swimmer, a small budget; its map file loads
    # in deploy like a linear one (kind "mlp", native SIMD evaluation) and lifts well enough
    # for the source policy.
    # Written as gzip through the .gz name, as the large PolarAnt maps are committed.
    m = tmp_path / "mlp.json.gz"
    res = lumos("calibrate", "--task", "rotated-swimmer", "--method", "mlp", "--sequences", "48",
                "--rollouts", "8", "--source-rollouts", "32", "--horizon", "12", "--hidden", "64",
                "--epochs", "1500", "--final-epochs", "1500", "--idle-ms", "0", "--device", "cpu",
                "--out", str(m), "--json")
    assert res.returncode == 0, res.stderr
    assert m.read_bytes()[:2] == b"\x1f\x8b"
    r = deploy_json("--task", "rotated-swimmer", "--undo", str(m), "--episodes", "2",
                    "--max-episode-steps", "300", "--rows", "source,lifted")
    lifted = rows(r)["lifted"]
    assert lifted["undo"].startswith("mlp 8->64->8"), lifted["undo"]
    assert r["ratio_lifted_over_source"] >= 0.9, r
    # the map's sample count is reported for either kind (it was null for MLP maps)
    assert r["map_target_samples"] == json.loads(res.stdout)["target_samples"] == 48 * 8 * 12


# --- drift monitor (--on-drift) -------------------------------------------------------------

SWITCHING = "lumos_bridge.examples.switching_target:make_env"
STATIONARY = "lumos_bridge.examples.switching_target:make_stationary"
RS_MAP = ROOT / "models/maps/matched-budget/rotated-swimmer.json"


def drift_deploy(target: str, *flags: str, env: dict | None = None) -> subprocess.CompletedProcess:
    # 2 worlds x 4 episodes of 300 steps: 1200 loop steps per row; the switching target
    # changes its frame from 45 to 135 degrees after each world's second episode (step 600).
    return lumos("deploy", "--target-env", target, "--source", "swimmer", "--undo", str(RS_MAP),
                 "--rows", "source,lifted", "--episodes", "8", "--worlds", "2",
                 "--max-episode-steps", "300", "--wait", "polite", "--json", *flags,
                 env=dict({"LUMOS_SWITCH_AFTER": "2", "LUMOS_SWITCH_DEG": "135"}, **(env or {})))


def test_drift_alarm_fires_after_the_switch_and_not_before():
    # Default false-alarm setting: windows of 50 steps, 5 spreads, 2 windows in a row.
    res = drift_deploy(SWITCHING, "--on-drift", "warn")
    assert res.returncode == 0, res.stderr
    r = json.loads(res.stdout)
    d = r["drift"]
    assert d["reference_windows"] == 24 and d["windows_checked"] == 24
    assert d["alarm"] is not None, d
    assert 600 <= d["alarm"]["step"] < 800, d["alarm"]
    # every window before the switch stays under the level
    assert max(d["statistics"][:12]) < d["config"]["threshold"], d["statistics"]
    assert not d["stopped"] and rows(r)["lifted"]["episodes"] == 8
    warnings = [l for l in res.stderr.splitlines() if "drift" in l]
    assert len(warnings) == 1 and warnings[0].startswith("lumos: warning: drift: row lifted step"), res.stderr


def test_no_drift_alarm_on_a_stationary_target():
    res = drift_deploy(STATIONARY, "--on-drift", "warn")
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)["drift"]
    assert d["alarm"] is None and d["windows_checked"] == 24, d
    assert "drift" not in res.stderr


def test_on_drift_recalibrate_stops_the_loop_and_names_the_command():
    res = drift_deploy(SWITCHING, "--on-drift", "recalibrate")
    assert res.returncode == 4, (res.returncode, res.stderr)
    r = json.loads(res.stdout)
    assert r["drift"]["stopped"] is True
    lifted = rows(r)["lifted"]
    assert lifted["steps"] < 1200 and lifted["episodes"] == 4  # the first 2 per world only
    last = [l for l in res.stderr.splitlines() if l.strip()][-1]
    assert last.startswith("lumos: deployment stopped at the drift alarm; recalibrate the map with: "
                           f"lumos calibrate --target-env {SWITCHING} --source swimmer --out {RS_MAP}"), last


def test_on_drift_stop_exits_with_its_own_status():
    res = drift_deploy(SWITCHING, "--on-drift", "stop")
    assert res.returncode == 3, (res.returncode, res.stderr)
    assert json.loads(res.stdout)["drift"]["stopped"] is True


@pytest.mark.parametrize("flags,needle", [
    (["--drift-window", "10"], "need --on-drift"),
    (["--on-drift", "warn", "--rows", "lifted"], "needs the rows source (its reference) and lifted"),
    (["--on-drift", "warn", "--drift-window", "0"], "--drift-window must be in 1..=1000000"),
    (["--on-drift", "warn", "--drift-threshold=-2"], "--drift-threshold must be a positive number"),
    (["--on-drift", "warn", "--drift-window", "1000"], "at least 8 are needed"),
])
def test_drift_flags_out_of_range(flags, needle):
    res = lumos("deploy", "--task", "rotated-swimmer", "--undo", str(RS_MAP), "--episodes", "2",
                "--max-episode-steps", "300", "--wait", "polite", *flags)
    line = one_line_error(res)
    assert needle in line, line
