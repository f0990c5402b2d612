"""Reliability end to end (issue 8): the real `lumos` binary, real simulator processes,
real iceoryx2 shared memory, real MuJoCo. Faults are injected with real signals and real
processes; nothing is mocked.

Each test that counts shared-memory segments runs the runtime in a directory holding
`config/iceoryx2.toml` with a prefix of its own (iceoryx2 reads that file relative to the
working directory, and the simulators inherit it), so the count covers exactly that test's
processes on a machine where other runs use /dev/shm at the same time.

Run with `LUMOS_BIN=target/release/lumos .venv/bin/python -m pytest -q tests/test_e2e_reliability.py`.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

import _helpers
from _helpers import BIN, PYTHON, ROOT, assert_balanced, ok_json, one_line_error


def lumos(*args: str, env: dict | None = None, cwd: Path = ROOT, timeout: float = 300) -> subprocess.CompletedProcess:
    return _helpers.lumos(*args, env=env, cwd=cwd, timeout=timeout)


class Iox:
    """A private iceoryx2 namespace: a working directory whose config/iceoryx2.toml sets
    a file prefix, and counters of the files that prefix owns."""

    def __init__(self, tmp_path: Path):
        self.prefix = f"lrt{os.getpid()}x{tmp_path.name[-12:].replace('-', '').replace('_', '')}_"[:40]
        self.cwd = tmp_path / "iox"
        (self.cwd / "config").mkdir(parents=True)
        (self.cwd / "config/iceoryx2.toml").write_text(f'[global]\nprefix = "{self.prefix}"\n')

    def shm(self) -> list[str]:
        # iceoryx2 keeps one `*.global_mgmt` segment per namespace for good (created by
        # the first node, reused by every later one); everything else belongs to a run.
        return sorted(p.name for p in Path("/dev/shm").iterdir()
                      if p.name.startswith(self.prefix) and not p.name.endswith(".global_mgmt"))

    def files(self) -> list[str]:
        """Every file of this namespace: /dev/shm segments and iceoryx2's node/service files."""
        found = self.shm()
        root = Path("/tmp/iceoryx2")
        if root.exists():
            found += sorted(str(p) for p in root.rglob(f"{self.prefix}*"))
        return found


@pytest.fixture
def iox(tmp_path):
    ns = Iox(tmp_path)
    yield ns
    # The namespace's persistent `.global_mgmt` segment goes with the test.
    for p in Path("/dev/shm").glob(f"{ns.prefix}*.global_mgmt"):
        p.unlink(missing_ok=True)


def children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid), "-f", "lumos_bridge.sim"],
                         capture_output=True, text=True).stdout.split()
    return sorted(int(p) for p in out)


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (exited, not yet reaped by its dead parent's reaper) is not running.
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def wait_for(cond, timeout: float, what: str, step: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(step)
    pytest.fail(f"timed out after {timeout} s waiting for {what}")


def checkpoint_done(path: Path) -> int:
    """Completed chunks in a checkpoint file (0 if absent); read as the resumed run would."""
    try:
        header, body = path.read_bytes().split(b"\n", 1)
    except (FileNotFoundError, ValueError):
        return 0
    return len(json.loads(body)["done"])


# --- kill -9 of the runtime, resume from the checkpoint -----------------------------------

CAL = ["--task", "rotated-halfcheetah", "--rollouts", "1200", "--source-rollouts", "1200",
       "--horizon", "30", "--chunk-worlds", "20", "--seed", "4", "--threads", "1"]


def test_killed_runtime_resumes_from_its_checkpoint_without_losing_or_double_counting(tmp_path, iox):
    # Reference: a fault-free run. Then the same run is killed with SIGKILL once its
    # checkpoint holds some chunks, its simulators must exit on their own (and, being the
    # last users, remove the dead runtime's services), and a run with --resume — on other
    # --sims, so other chunks — must end with exactly the reference's samples and (to float
    # summation order) its map, leaving no shared-memory file behind.
    ref = ok_json(lumos("calibrate", *CAL, "--sims", "2", "--json", "--out", str(tmp_path / "ref.json"), cwd=iox.cwd))
    assert iox.files() == [], iox.files()

    ck = tmp_path / "run.ckpt"
    hurt = tmp_path / "hurt.json"
    proc = subprocess.Popen([str(BIN), "calibrate", *CAL, "--sims", "2", "--json", "--out", str(hurt),
                             "--checkpoint", str(ck), "--checkpoint-every", "3"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=iox.cwd)
    sims = wait_for(lambda: (lambda c: c if len(c) == 2 else None)(children(proc.pid)), 60, "2 simulators")
    wait_for(lambda: checkpoint_done(ck) >= 12, 120, "a checkpoint with 12 chunks", step=0.01)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    done_at_kill = checkpoint_done(ck)
    total_chunks = 2 * 1200 // 20
    assert done_at_kill < total_chunks, "the run finished before it was killed; nothing was tested"
    # The orphaned simulators watch their parent and exit by themselves.
    wait_for(lambda: not any(alive(p) for p in sims), 15, f"orphaned simulators {sims} to exit")
    assert not hurt.exists()

    r = ok_json(lumos("calibrate", *CAL, "--sims", "3", "--json", "--out", str(hurt),
                      "--resume", str(ck), cwd=iox.cwd))
    assert r["resumed_from"] == str(ck)
    carried = r["carried_over"]
    assert carried["chunks"] >= done_at_kill
    assert 0 < carried["target_samples"] < ref["target_samples"]
    assert r["target_samples"] == ref["target_samples"] == 1200 * 30
    assert r["target"]["rollouts"] == 1200
    assert r["source_samples"] == ref["source_samples"] == 1200 * 30
    assert r["target"]["sent"] == 1200 * 30
    assert_balanced(r)
    a = np.asarray(json.loads((tmp_path / "ref.json").read_text())["a"])
    b = np.asarray(json.loads(hurt.read_text())["a"])
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-6 * max(1.0, ref["condition_number"] ** 0.5))
    assert iox.files() == [], iox.files()


def test_resume_refuses_other_settings_and_a_finished_checkpoint_samples_nothing(tmp_path):
    ck = tmp_path / "c.ckpt"
    small = ["--task", "rotated-swimmer", "--rollouts", "40", "--horizon", "10", "--chunk-worlds", "10",
             "--seed", "2", "--threads", "1"]
    first = ok_json(lumos("calibrate", *small, "--json", "--out", str(tmp_path / "a.json"), "--checkpoint", str(ck)))
    assert first["checkpoints_written"] >= 1 and first["resumed_from"] is None
    for flag, value, field in [("--seed", "3", "--seed"), ("--rollouts", "41", "--rollouts"),
                               ("--task", "rotated-halfcheetah", "--task"), ("--horizon", "11", "--horizon")]:
        args = list(small)
        args[args.index(flag) + 1] = value
        line = one_line_error(lumos("calibrate", *args, "--out", str(tmp_path / "b.json"), "--resume", str(ck)))
        assert f"written with {field} = " in line and str(ck) in line, line
    # Same settings, every chunk already done: nothing is sampled, the map is the same.
    again = ok_json(lumos("calibrate", *small, "--json", "--out", str(tmp_path / "b.json"), "--resume", str(ck)))
    assert again["carried_over"]["target_samples"] == again["target_samples"] == first["target_samples"]
    assert again["target"]["sent"] == first["target"]["sent"]
    assert json.loads((tmp_path / "a.json").read_text())["a"] == json.loads((tmp_path / "b.json").read_text())["a"]


def _valid_checkpoint(tmp_path: Path) -> bytes:
    ck = tmp_path / "good.ckpt"
    ok_json(lumos("calibrate", "--task", "rotated-swimmer", "--rollouts", "20", "--horizon", "9",
                  "--threads", "1", "--json", "--out", str(tmp_path / "g.json"), "--checkpoint", str(ck)))
    return ck.read_bytes()


def test_corrupt_or_truncated_checkpoints_are_refused(tmp_path):
    good = _valid_checkpoint(tmp_path)
    header, body = good.split(b"\n", 1)
    i = body.index(b'"counts":[') + len(b'"counts":[')
    flipped = body[:i] + (b"7" if body[i:i + 1] != b"7" else b"8") + body[i + 1:]
    cases = {
        "truncated": (good[: len(good) // 2], "truncated"),
        "flipped": (header + b"\n" + flipped, "checksum mismatch"),
        "garbage": (b"\x00\x01not a checkpoint", "no header line"),
        "empty": (b"", "no header line"),
        "wrong-format": (b'{"format":"lumos-mlp-checkpoint","version":1,"bytes":2,"fnv1a64":"0"}\n{}', "format is 'lumos-mlp-checkpoint'"),
        "unknown-key": (b'{"format":"lumos-lin-checkpoint","version":1,"bytes":2,"fnv1a64":"0","extra":1}\n{}', "unknown field `extra`"),
    }
    for name, (data, needle) in cases.items():
        p = tmp_path / f"{name}.ckpt"
        p.write_bytes(data)
        line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", "--rollouts", "20", "--horizon", "9",
                                    "--out", str(tmp_path / "x.json"), "--resume", str(p)))
        assert needle in line and str(p) in line, (name, line)
    missing = tmp_path / "nope.ckpt"
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", "--resume", str(missing)))
    assert "cannot read checkpoint" in line and str(missing) in line
    assert not (tmp_path / "x.json").exists()


# --- shared memory and run ids ------------------------------------------------------------

def test_stale_shared_memory_of_a_crashed_run_is_cleaned_at_start(tmp_path, iox):
    # The runtime and all its simulators die at once (kill -9 of the whole run, as an OOM
    # kill or a container stop would): nobody is left to clean up, so the run's nodes,
    # services and /dev/shm segments stay. The next run must remove them before it starts,
    # and finish leaving nothing of either run behind.
    args = ["calibrate", "--task", "rotated-swimmer", "--rollouts", "3000", "--horizon", "30",
            "--chunk-worlds", "20", "--threads", "1", "--sims", "2", "--json"]
    proc = subprocess.Popen([str(BIN), *args, "--out", str(tmp_path / "a.json")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=iox.cwd)
    sims = wait_for(lambda: (lambda c: c if len(c) == 2 else None)(children(proc.pid)), 60, "2 simulators")
    time.sleep(2.0)
    for pid in [proc.pid, *sims]:
        os.kill(pid, signal.SIGKILL)
    proc.communicate(timeout=30)
    wait_for(lambda: not any(alive(p) for p in sims), 15, "the killed simulators to be gone")
    stale = iox.shm()
    assert len(stale) >= 4, stale  # data segments, connections, dynamic configs of the dead run
    r = ok_json(lumos(*args[:4], "200", *args[5:], "--out", str(tmp_path / "b.json"), cwd=iox.cwd))
    assert r["stale_nodes_cleaned"] >= 3, r  # the runtime and both simulators
    assert r["target_samples"] == 200 * 30
    assert_balanced(r)
    assert iox.files() == [], iox.files()


def test_second_runtime_on_the_same_run_id_is_refused(tmp_path):
    run_id = f"rel{os.getpid()}dup"
    first = subprocess.Popen([str(BIN), "calibrate", "--task", "rotated-halfcheetah", "--rollouts", "600",
                              "--horizon", "30", "--chunk-worlds", "20", "--threads", "1", "--run-id", run_id,
                              "--json", "--out", str(tmp_path / "a.json")],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    wait_for(lambda: children(first.pid), 60, "the first runtime's simulator")
    second = lumos("calibrate", "--task", "rotated-swimmer", "--rollouts", "10", "--run-id", run_id,
                   "--out", str(tmp_path / "b.json"))
    line = one_line_error(second)
    assert f"run id '{run_id}' is in use" in line and f"pid {first.pid}" in line, line
    out, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    r = json.loads(out)
    assert r["run_id"] == run_id and r["target_samples"] == 600 * 30
    assert_balanced(r)
    assert not (tmp_path / "b.json").exists()


def test_bad_run_id():
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", "--run-id", "a/b"))
    assert "--run-id must be 1 to 64 characters" in line and "'a/b'" in line


def test_foreign_simulator_joining_a_running_service_is_kept_out(tmp_path):
    # A simulator of another task (other obs dimension) started by hand on the live run's
    # service, once as a second sim 0 and once as an unknown sim id: it is refused at the
    # door with its own one-line error, and the run ends with exactly its own samples.
    run_id = f"rel{os.getpid()}foreign"
    ck = tmp_path / "c.ckpt"
    proc = subprocess.Popen([str(BIN), "calibrate", "--task", "rotated-swimmer", "--rollouts", "4000",
                             "--horizon", "40", "--chunk-worlds", "20", "--threads", "1", "--run-id", run_id,
                             "--json", "--out", str(tmp_path / "a.json"), "--checkpoint", str(ck),
                             "--checkpoint-every", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    # A first checkpoint means the handshake is over: the run's own simulator holds its slot.
    wait_for(lambda: checkpoint_done(ck) >= 1, 120, "sampling to start", step=0.02)
    env = dict(os.environ, PYTHONPATH=str(ROOT / "sim_bridge"))
    for sim_id, why in (("0", "that slot is taken by a running simulator"), ("7", "the run has no such simulator slot")):
        intruder = subprocess.run([str(PYTHON), "-m", "lumos_bridge.sim", "--run-id", run_id, "--sim-id", sim_id,
                                   "--task", "rotated-ant", "--parent-pid", str(os.getpid())],
                                  capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
        assert intruder.returncode == 2, (sim_id, intruder.returncode, intruder.stderr)
        lines = [l for l in intruder.stderr.splitlines() if l.strip()]
        assert len(lines) == 1 and lines[0].startswith(f"lumos-sim: cannot join run '{run_id}' as simulator {sim_id}: {why}"), intruder.stderr
    assert proc.poll() is None, "the run ended before the intruders came; nothing was tested"
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    r = json.loads(out)
    assert r["target_samples"] == 4000 * 40 and r["dead_simulators"] == []
    assert_balanced(r)


def test_policy_process_dying_during_deploy_stops_the_loop_safely(tmp_path):
    # kill -9 of the policy process mid-episode: the loop must stop within a bounded time
    # with one clear line, and leave no simulator behind.
    proc = subprocess.Popen([str(BIN), "deploy", "--task", "rotated-swimmer",
                             "--undo", str(ROOT / "models/maps/matched-budget/rotated-swimmer.json"),
                             "--episodes", "200", "--rows", "lifted", "--wait", "polite"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)

    def policy_pids():
        out = subprocess.run(["pgrep", "-P", str(proc.pid), "-f", "policy serve"],
                             capture_output=True, text=True).stdout.split()
        return [int(p) for p in out]

    policy = wait_for(policy_pids, 60, "the policy process")
    sims = wait_for(lambda: children(proc.pid), 60, "the deploy simulator")
    time.sleep(2.0)  # mid-episode
    assert proc.poll() is None, "the deployment ended before the fault; nothing was tested"
    t_kill = time.monotonic()
    os.kill(policy[0], signal.SIGKILL)
    out, err = proc.communicate(timeout=60)
    stopped_after = time.monotonic() - t_kill
    assert stopped_after < 35, stopped_after
    res = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    line = one_line_error(res)
    assert "polic" in line, line
    wait_for(lambda: not any(alive(p) for p in sims), 15, "the deploy simulator to exit")


# --- bad input ----------------------------------------------------------------------------

def test_truncated_policy_file(tmp_path):
    models = tmp_path / "models"
    shutil.copytree(ROOT / "models/tasks", models / "tasks")
    (models / "swimmer").mkdir()
    shutil.copy(ROOT / "models/swimmer/obs_norm.json", models / "swimmer")
    good = (ROOT / "models/swimmer/policy.pt").read_bytes()
    (models / "swimmer/policy.pt").write_bytes(good[: len(good) // 2])
    res = lumos("calibrate", "--task", "rotated-swimmer", "--actions", "source", "--rollouts", "4",
                "--out", str(tmp_path / "m.json"),
                env={"LUMOS_MODELS_DIR": str(models), "LUMOS_TASKS_DIR": str(models / "tasks")})
    line = one_line_error(res)
    assert "policy.pt" in line, line
    assert not (tmp_path / "m.json").exists()


def test_corrupt_or_truncated_undo_maps_are_refused(tmp_path):
    # `lumos deploy` reads the map before any process starts: every damaged file is one
    # line naming the file, and nothing runs.
    text = (ROOT / "models/maps/matched-budget/rotated-swimmer.json").read_text()
    m = json.loads(text)
    cases = {
        "truncated": text[: len(text) // 2],
        "empty": "",
        "binary": "\x00\x01\x02",
        "short-row": json.dumps({**m, "a": [row[:-1] for row in m["a"]]}),
        "wrong-type": json.dumps({**m, "d_t": "eight"}),
        "other-task": json.dumps({**m, "task": "rotated-ant"}),
    }
    for name, data in cases.items():
        p = tmp_path / f"{name}.json"
        p.write_text(data)
        res = lumos("deploy", "--task", "rotated-swimmer", "--undo", str(p), "--episodes", "1",
                    "--rows", "lifted", "--wait", "polite", timeout=60)
        line = one_line_error(res)
        assert str(p) in line, (name, line)


@pytest.mark.parametrize("text,needle", [
    ('{"task": "rotated-swimmer", "rollouts": 5', "EOF while parsing"),
    ('{"task": "rotated-swimmer", "rollouts": "many"}', "invalid type: string \"many\""),
    ('{"task": "rotated-swimmer", "checkpoint_every": -1}', "invalid value: integer `-1`"),
    ('{"task": "rotated-swimmer", "checkpoint_secs": 0}', "--checkpoint-secs must be in (0, 86400]"),
    ('[1, 2]', "invalid type: integer `1`"),
])
def test_bad_config_files(tmp_path, text, needle):
    cfg = tmp_path / "c.json"
    cfg.write_text(text)
    line = one_line_error(lumos("calibrate", "--config", str(cfg), "--out", str(tmp_path / "m.json")))
    assert needle in line, line
    assert not (tmp_path / "m.json").exists()


@pytest.mark.parametrize("flags,needle", [
    (["--checkpoint-every", "0"], "--checkpoint-every must be at least 1"),
    (["--checkpoint-secs", "0"], "--checkpoint-secs must be in (0, 86400]"),
    (["--checkpoint-secs", "nan"], "--checkpoint-secs must be in (0, 86400]"),
    (["--sequences", "0"], "--sequences must be at least 1"),
    (["--source-rollouts", "0"], "--source-rollouts must be at least 1"),
    (["--horizon", "0"], "--horizon must be in 1..=100000"),
    (["--chunk-worlds", "0"], "--chunk-worlds must be at least 1"),
    (["--threads", "0"], "threads per simulator must be in 1..=256"),
    (["--sims", "65"], "--sims must be in 1..=64"),
    (["--checkpoint", "m.json", "--out", "m.json"], "is the map's --out path"),
])
def test_more_out_of_range_flags(flags, needle):
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", *flags))
    assert needle in line, line


@pytest.mark.parametrize("flags,needle", [
    (["--sims", "0"], "--sims must be in 1..=64"),
    (["--duration", "0s"], "duration must be in (0 s, 7 d]"),
    (["--duration", "soon"], "expected a duration like 600s"),
])
def test_stress_out_of_range_flags(flags, needle):
    res = lumos("stress", *flags)
    assert res.returncode == 2, res
    assert "panicked" not in res.stderr and needle in res.stderr, res.stderr


# --- stress -------------------------------------------------------------------------------

def test_stress_smoke(tmp_path, iox):
    # A short stress: 4 simulators, calibrations back to back for a few seconds. The long
    # run (10 minutes) is a command, recorded in docs/RELIABILITY.md, not a CI step.
    r = ok_json(lumos("stress", "--sims", "4", "--duration", "2s", "--task", "rotated-swimmer",
                      "--rollouts", "64", "--horizon", "12", "--chunk-worlds", "8", "--json",
                      "--out-dir", str(tmp_path / "maps"), cwd=iox.cwd))
    assert r["calibrations"] >= 1 and r["failures"] == []
    assert r["dropped"] == 0
    assert r["sent"] == r["accumulated"] + r["rejected"]["nonfinite"]
    assert r["target"]["accounting"]["accumulated"] == r["calibrations"] * 64 * 12
    assert r["memory"]["sim_processes"] >= 4 and r["memory"]["sim_peak_rss_kib"] > 10_000
    assert r["memory"]["runtime_peak_rss_kib"] > 0
    assert r["batch_ingest_us"]["count"] > 0 and r["chunk_roundtrip_ms"]["count"] > 0
    assert r["shared_memory"]["leftover_services"] == [] and r["shared_memory"]["leftover_sims"] == 0
    d = r["deploy"]  # the closed loop ran alongside, on the first round's map
    assert d["failures"] == [] and d["runs"] >= 1 and d["steps"] >= 1000, d
    assert d["loop_p50_us"] > 0 and d["policy_peak_rss_kib"] > 0, d
    assert iox.files() == [], iox.files()
