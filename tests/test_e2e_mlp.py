"""End-to-end LUMOS (`lumos calibrate --method mlp`): the real binary, real simulator
processes, real iceoryx2 shared memory, real MuJoCo and real tch training. Nothing is
mocked.

Run with `LUMOS_BIN=target/release/lumos .venv/bin/python -m pytest -q tests/test_e2e_mlp.py`.
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

import _helpers
from _helpers import ROOT, assert_balanced


# MLP training is slow: a longer default timeout than the other e2e files'.
def lumos(*args: str, env: dict | None = None, timeout: float = 900) -> subprocess.CompletedProcess:
    return _helpers.lumos(*args, env=env, timeout=timeout)


def calibrate_json(*args: str) -> dict:
    return _helpers.calibrate_json(*args, timeout=900)


def one_line_error(res: subprocess.CompletedProcess) -> str:
    # A capped buffer prints a `lumos: note:` line beside the error.
    return _helpers.one_line_error(res, skip_notes=True)


# --- the map file, evaluated independently of the runtime: lumos_bridge.map_file, numpy ---

def held_out_target_obs(task: str, horizon: int, n_seq: int = 6, n_roll: int = 16, seed: int = 999) -> np.ndarray:
    """Fresh target rollouts under random actions (the distribution the map was trained on)."""
    from lumos_bridge.tasks import make_simulator
    sim = make_simulator(task, "target", 1)
    rng = np.random.default_rng(seed)
    out = []
    for j in range(n_seq):
        acts = rng.uniform(sim.act_low, sim.act_high, size=(horizon - 1, sim.act_dim))
        obs = sim.open_loop(acts, [(seed, 1, 10_000 + j, r) for r in range(n_roll)], horizon)
        out.append(obs.reshape(-1, obs.shape[-1]))
    return np.concatenate(out)


MLP_SMALL = ["--method", "mlp", "--sequences", "48", "--rollouts", "8", "--source-rollouts", "32",
             "--horizon", "12", "--hidden", "64", "--epochs", "1500", "--final-epochs", "1500",
             "--idle-ms", "0", "--device", "cpu"]


def test_mlp_and_faer_agree_on_a_linear_target(tmp_path):
    """rotated-swimmer is affine: LUMOS (MLP) and LUMOS-LIN (faer) must lift target
    observations alike. Tolerance: RMS difference below 0.1 of the lifted observations'
    own RMS spread (measured: see docs/MLP.md)."""
    lin = calibrate_json("--task", "rotated-swimmer", "--method", "lin", "--sequences", "16",
                         "--rollouts", "256", "--horizon", "24", "--out", str(tmp_path / "lin.json"))
    mlp = calibrate_json("--task", "rotated-swimmer", *MLP_SMALL, "--out", str(tmp_path / "mlp.json"))
    assert mlp["method"] == "mlp" and lin["method"] == "lin"
    assert_balanced(mlp)
    assert mlp["target_samples"] == 48 * 8 * 12 == mlp["target"]["accumulated"]
    assert mlp["target_rollouts_kept"] == 48 * 8 and mlp["target_rollouts_dropped_by_cap"] == 0
    m_lin = json.loads((tmp_path / "lin.json").read_text())
    m_mlp = json.loads((tmp_path / "mlp.json").read_text())
    assert m_mlp["kind"] == "mlp" and m_mlp["d_t"] == 8 and m_mlp["d_s"] == 8
    x = held_out_target_obs("rotated-swimmer", 12)
    from lumos_bridge.map_file import lift
    y_lin, y_mlp = lift(m_lin, x), lift(m_mlp, x)
    spread = np.sqrt(((y_lin - y_lin.mean(0)) ** 2).mean())
    rel = np.sqrt(((y_lin - y_mlp) ** 2).mean()) / spread
    print(f"relative RMS difference MLP vs LIN: {rel:.4f}; runtime verification: {mlp['verification']}")
    assert rel < 0.1, rel
    # The runtime's own held-out verification against the ground truth agrees.
    assert mlp["verification"]["truth"] == "linear" and mlp["verification"]["relative_rms"] < 0.1


def test_nan_batches_are_quarantined_and_counted(tmp_path):
    r = calibrate_json("--target-env", "lumos_bridge.examples.nan_target:make_env", "--source", "halfcheetah",
                       "--method", "mlp", "--sequences", "2", "--rollouts", "64", "--source-rollouts", "16",
                       "--chunk-worlds", "8", "--horizon", "12", "--epochs", "20", "--hidden", "16",
                       "--device", "cpu", "--out", str(tmp_path / "nan.json"))
    t = r["target"]
    assert t["rejected"]["nonfinite"] > 0
    assert t["accumulated"] + t["rejected"]["nonfinite"] == t["sent"] == 2 * 64 * 12
    # Chunks with a NaN batch are quarantined whole: their rollouts are counted, not used.
    assert r["target_rollouts_quarantined"] > 0
    assert r["target_samples"] + r["target_samples_quarantined_finite"] == t["accumulated"]
    assert r["target_rollouts"] + r["target_rollouts_quarantined"] == 2 * 64
    assert r["verification"] is None
    assert_balanced(r)


def test_resume_continues_exactly(tmp_path):
    common = ["--task", "rotated-swimmer", "--method", "mlp", "--sequences", "6", "--rollouts", "4",
              "--source-rollouts", "8", "--horizon", "9", "--hidden", "16", "--idle-ms", "0",
              "--device", "cpu", "--verify-rollouts", "0"]
    straight = calibrate_json(*common, "--epochs", "120", "--final-epochs", "0", "--out", str(tmp_path / "a.json"))
    ck = tmp_path / "ck.bin"
    first = calibrate_json(*common, "--epochs", "50", "--final-epochs", "0", "--checkpoint", str(ck),
                           "--out", str(tmp_path / "b1.json"))
    assert first["epochs"] == 50 and ck.exists()
    resumed = calibrate_json(*common, "--epochs", "120", "--final-epochs", "0", "--resume", str(ck),
                             "--out", str(tmp_path / "b2.json"))
    # Nothing was sampled again: the checkpoint held every chunk.
    assert resumed["target"]["accumulated"] == 0 and resumed["target_samples"] == straight["target_samples"]
    assert resumed["epochs"] == 120 and resumed["resumed_from"] == str(ck)
    a = json.loads((tmp_path / "a.json").read_text())
    b = json.loads((tmp_path / "b2.json").read_text())
    assert a["layers"] == b["layers"], "resumed training must end on the very weights of a straight run"
    assert a["input_norm"] == b["input_norm"] and a["output_norm"] == b["output_norm"]
    assert straight["fast_loss"] is False and resumed["fast_loss"] is False
    # A resume may switch to the fast evaluation of the same loss: reported, nothing
    # sampled again, and the same map up to float rounding.
    fast = calibrate_json(*common, "--epochs", "120", "--final-epochs", "0", "--resume", str(ck), "--fast-loss",
                          "--checkpoint", str(tmp_path / "ck_fast.bin"), "--out", str(tmp_path / "b3.json"))
    assert fast["fast_loss"] is True and fast["target"]["accumulated"] == 0 and fast["epochs"] == 120
    c = json.loads((tmp_path / "b3.json").read_text())
    for la, lc in zip(a["layers"], c["layers"]):
        wa, wc = np.asarray(la["w"]), np.asarray(lc["w"])
        assert np.abs(wa - wc).max() <= 1e-3 * max(1.0, np.abs(wa).max())


@pytest.mark.parametrize("content,needle", [
    (b"", "not a lumos MLP checkpoint"),
    (b"LUMOSMLP\x01\x00\x00\x00\x00\x00\x00\x00\xff\xff\x00\x00\x00\x00\x00\x00{", "truncated"),
])
def test_corrupt_checkpoint_is_a_one_line_error(tmp_path, content, needle):
    bad = tmp_path / "bad.bin"
    bad.write_bytes(content)
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", "--method", "mlp", "--resume", str(bad),
                                "--device", "cpu"))
    assert needle in line and "bad.bin" in line, line


def test_flipped_byte_in_a_real_checkpoint(tmp_path):
    ck = tmp_path / "ck.bin"
    calibrate_json("--task", "rotated-swimmer", "--method", "mlp", "--sequences", "2", "--rollouts", "2",
                   "--horizon", "5", "--epochs", "5", "--hidden", "8", "--device", "cpu", "--verify-rollouts", "0",
                   "--checkpoint", str(ck), "--out", str(tmp_path / "m.json"))
    data = bytearray(ck.read_bytes())
    data[len(data) // 2] ^= 0x10
    ck.write_bytes(bytes(data))
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", "--method", "mlp", "--sequences", "2",
                                "--rollouts", "2", "--horizon", "5", "--resume", str(ck), "--device", "cpu"))
    assert "checksum mismatch" in line and "ck.bin" in line


def test_buffer_cap_subsamples_and_counts(tmp_path):
    # One rollout of each of 4 sequences: 4 x 256 steps x 8 dims x 4 bytes = 32 KiB, so
    # 1 MiB holds 32 of the 64 planned rollouts per sequence.
    r = calibrate_json("--task", "rotated-swimmer", "--method", "mlp", "--sequences", "4", "--rollouts", "64",
                       "--source-rollouts", "8", "--horizon", "256", "--hidden", "8", "--epochs", "3",
                       "--buffer-mb", "1", "--device", "cpu", "--verify-rollouts", "0",
                       "--out", str(tmp_path / "cap.json"))
    quota = (1 << 20) // (4 * 256 * 8 * 4)
    assert r["buffer_quota"] == quota == 32
    assert r["target_rollouts_kept"] == 4 * quota
    assert r["target_rollouts_kept"] + r["target_rollouts_dropped_by_cap"] == r["target_rollouts"] == 4 * 64
    assert r["target_samples"] == r["target"]["accumulated"] == 4 * 64 * 256


def test_buffer_too_small_and_bad_flags():
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", "--method", "mlp", "--sequences", "500",
                                "--horizon", "1000", "--buffer-mb", "1", "--device", "cpu"))
    assert "raise --buffer-mb to at least" in line
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", "--method", "mlp", "--lr=-1", "--device", "cpu"))
    assert "--lr" in line


def test_obs_dim_mismatch_with_mlp(tmp_path):
    import shutil
    tasks = tmp_path / "tasks"
    shutil.copytree(ROOT / "models/tasks", tasks)
    spec = json.loads((tasks / "rotated-swimmer.json").read_text())
    spec["obs_dim"] = 9
    spec["ground_truth_undo"]["cols"] = 9
    (tasks / "rotated-swimmer.json").write_text(json.dumps(spec))
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", "--method", "mlp", "--rollouts", "4",
                                "--device", "cpu", env={"LUMOS_TASKS_DIR": str(tasks)}))
    assert "obs_dim" in line


@pytest.mark.parametrize("flags,needle", [
    (["--branch-inputs", "0,0"], "distinct"),
    (["--branch-inputs", "x"], "expected `all`, `auto`"),
    (["--branch-inputs", "auto", "--holdout", "0"], "--holdout"),
    (["--branch-inputs", "1", "--mlp-arch", "plain"], "--mlp-arch residual"),
    (["--branch-inputs", "3,99"], "0..8"),
    (["--branch-outputs", "0,0"], "distinct"),
    (["--branch-margin=-1", "--branch-inputs", "auto"], "--branch-margin"),
    (["--branch-outputs", "auto", "--holdout", "0"], "--holdout"),
    (["--branch-outputs", "1", "--mlp-arch", "plain"], "--mlp-arch residual"),
    (["--branch-outputs", "3,99"], "0..8"),
    (["--loss-weights", "noise", "--mlp-loss", "cumulative"], "--mlp-loss per-step"),
    (["--loss-weights", "noise", "--source-rollouts", "1"], "--source-rollouts >= 2"),
    (["--fast-loss", "--debias"], "--fast-loss cannot be combined with --debias"),
    (["--train-parallel", "0"], "--train-parallel must be in 1..=64, got 0"),
    (["--train-threads", "0"], "--train-threads must be in 1..=1024, got 0"),
    (["--head-threads", "0"], "--head-threads must be in 1..=1024, got 0"),
])
def test_bad_branch_inputs_are_one_line_errors_before_any_sample(flags, needle):
    res = lumos("calibrate", "--task", "rotated-swimmer", "--method", "mlp", "--sequences", "8", "--rollouts", "4",
                "--device", "cpu", "--json", *flags)
    line = one_line_error(res)
    assert needle in line, line
    assert "target samples" not in line or "0 target samples" in line


def chosen_by_margin(b: dict, margin: float):
    """The set an `auto` record must have chosen: walking the candidates in order, one
    replaces the incumbent when its paired held-out loss difference to it is below
    -margin standard errors; the search stops after two candidates in a row that do not."""
    assert len(b["paired"]) == len(b["candidates"]) - 1
    chosen, worse = None, 0
    for (keep, _), (mean, se) in zip(b["candidates"][1:], b["paired"]):
        assert worse < 2, "the search went on after two candidates that did not improve"
        if mean < -margin * se:
            chosen, worse = keep, 0
        else:
            worse += 1
    return chosen


def test_branch_inputs_auto_picks_a_prefix_by_held_out_loss_and_masks_the_branch(tmp_path):
    """polar-halfcheetah, tiny budget, with the debiased loss: `auto` trains the all-input
    network, then candidates on the top-ranked components; the report lists them with their
    held-out losses, and the map's first layer reads only the chosen components (the skip
    reads all)."""
    out = tmp_path / "auto.json"
    r = calibrate_json("--task", "polar-halfcheetah", "--method", "mlp", "--sequences", "40", "--rollouts", "6",
                       "--source-rollouts", "6", "--hidden", "32", "--epochs", "40", "--final-epochs", "40",
                       "--batch-sequences", "10", "--idle-ms", "0", "--device", "cpu", "--verify-rollouts", "16",
                       "--branch-inputs", "auto", "--debias", "--branch-margin", "1", "--out", str(out))
    assert r["debias"] is True
    b = r["branch_inputs"]
    assert b["mode"] == "auto" and len(b["scores"]) == 17
    assert b["candidates"][0][0] is None and len(b["candidates"]) >= 3
    assert b["inputs"] == chosen_by_margin(b, 1.0)
    # Candidate k holds the k highest-scoring components.
    order = sorted(range(17), key=lambda j: (-b["scores"][j], j))
    for k, (keep, _) in enumerate(b["candidates"][1:], start=1):
        assert keep == sorted(order[:k])
    m = json.loads(out.read_text())
    w0 = np.asarray(m["layers"][0]["w"])
    keep = b["inputs"] if b["inputs"] is not None else list(range(17))
    masked = [j for j in range(17) if j not in keep]
    assert np.all(w0[:, masked] == 0.0) and np.any(w0[:, keep] != 0.0)
    assert r["target_samples"] == r["target"]["accumulated"] == 40 * 6 * 17


def test_noise_loss_weights_run_end_to_end_and_are_reported(tmp_path):
    """polar-halfcheetah, tiny budget: `--loss-weights noise` trains, its report gives the
    weights' range (the first steps, known almost exactly, weigh far more than the late
    ones), and the uniform run reports no range."""
    common = ("--task", "polar-halfcheetah", "--method", "mlp", "--sequences", "30", "--rollouts", "4",
              "--source-rollouts", "4", "--hidden", "16", "--epochs", "20", "--final-epochs", "20",
              "--batch-sequences", "10", "--idle-ms", "0", "--device", "cpu", "--verify-rollouts", "8")
    r = calibrate_json(*common, "--loss-weights", "noise", "--out", str(tmp_path / "noise.json"))
    lw = r["loss_weights"]
    assert lw["mode"] == "noise"
    lo, hi = lw["range"]
    assert 0 < lo < hi and hi / lo > 10, lw
    assert r["target_samples"] == 30 * 4 * r["horizon"]
    assert np.isfinite(r["verification"]["relative_rms"])
    u = calibrate_json(*common, "--out", str(tmp_path / "uniform.json"))
    assert u["loss_weights"] == {"mode": "uniform", "range": None}


def test_branch_outputs_auto_and_list(tmp_path):
    """polar-halfcheetah, tiny budget. A listed set: the map's last layer writes only those
    source components (the others are the skip's and the bias's). `auto`: after the
    inputs' choice, candidates on the top-ranked outputs; the report's choice is the
    candidate with the lowest held-out loss, and the map honours it."""
    common = ("--task", "polar-halfcheetah", "--method", "mlp", "--sequences", "40", "--rollouts", "6",
              "--source-rollouts", "6", "--hidden", "32", "--epochs", "40", "--final-epochs", "40",
              "--batch-sequences", "10", "--idle-ms", "0", "--device", "cpu", "--verify-rollouts", "16")

    def written(path):
        w = np.asarray(json.loads(path.read_text())["layers"][-1]["w"])
        return [i for i in range(w.shape[0]) if np.any(w[i] != 0.0)]

    out = tmp_path / "list.json"
    r = calibrate_json(*common, "--branch-inputs", "11,12", "--branch-outputs", "12,11", "--out", str(out))
    assert r["branch_outputs"] == {"mode": "list", "outputs": [11, 12]}
    assert written(out) == [11, 12]
    out = tmp_path / "auto.json"
    r = calibrate_json(*common, "--branch-inputs", "11,12", "--branch-outputs", "auto", "--branch-margin", "1",
                       "--out", str(out))
    b = r["branch_outputs"]
    assert b["mode"] == "auto" and len(b["scores"]) == 17
    assert b["candidates"][0][0] is None and len(b["candidates"]) >= 3
    assert b["outputs"] == chosen_by_margin(b, 1.0)
    order = sorted(range(17), key=lambda j: (-b["scores"][j], j))
    for k, (keep, _) in enumerate(b["candidates"][1:], start=1):
        assert keep == sorted(order[:k])
    if b["outputs"] is not None:
        assert set(written(out)) <= set(b["outputs"])


def test_fast_loss_trains_the_same_map_and_is_reported(tmp_path):
    """polar-halfcheetah, tiny budget, the same seed and data: `--fast-loss` averages each
    sequence's kept rollouts before the network's affine parts, the same loss in exact
    arithmetic. Its map must lift held-out target observations as the default per-rollout
    loss's map does, up to float rounding carried through training (RMS difference below
    0.1 % of the lifted spread; measured 3e-8), and the report says which loss ran."""
    common = ("--task", "polar-halfcheetah", "--method", "mlp", "--sequences", "30", "--rollouts", "4",
              "--source-rollouts", "4", "--hidden", "32", "--epochs", "60", "--final-epochs", "60",
              "--batch-sequences", "10", "--idle-ms", "0", "--device", "cpu", "--verify-rollouts", "8",
              "--branch-inputs", "9,10,11,12", "--branch-outputs", "10,11,12")
    slow = calibrate_json(*common, "--out", str(tmp_path / "slow.json"))
    fast = calibrate_json(*common, "--fast-loss", "--out", str(tmp_path / "fast.json"))
    assert slow["fast_loss"] is False and fast["fast_loss"] is True
    assert fast["target_samples"] == slow["target_samples"] == 30 * 4 * 17
    from lumos_bridge.map_file import lift
    m_slow = json.loads((tmp_path / "slow.json").read_text())
    m_fast = json.loads((tmp_path / "fast.json").read_text())
    x = held_out_target_obs("polar-halfcheetah", 17)
    y_slow, y_fast = lift(m_slow, x), lift(m_fast, x)
    spread = np.sqrt(((y_slow - y_slow.mean(0)) ** 2).mean())
    rel = np.sqrt(((y_slow - y_fast) ** 2).mean()) / spread
    print(f"relative RMS difference fast vs per-rollout loss: {rel:.2e}")
    assert rel < 1e-3, rel
    # Not the same map by accident: the networks trained away from the linear start.
    assert slow["loss"]["last"] < slow["loss"]["first"]


def test_a_resume_restores_the_trained_candidates_and_members(tmp_path):
    """The networks trained after sampling (auto's candidates, the ensemble's members) are
    written to <checkpoint>.nets/ as each finishes. A run stopped in that phase resumes
    without training them again: here the files of one candidate and one member are
    removed and another is damaged, as a kill would leave them at worst, and the resumed
    run must restore the rest, train those three again and write the very same map."""
    common = ("--task", "polar-halfcheetah", "--method", "mlp", "--sequences", "40", "--rollouts", "6",
              "--source-rollouts", "6", "--hidden", "32", "--epochs", "40", "--final-epochs", "40",
              "--batch-sequences", "10", "--idle-ms", "0", "--device", "cpu", "--verify-rollouts", "16",
              "--branch-inputs", "auto", "--branch-outputs", "auto", "--branch-margin", "1", "--ensemble", "3",
              "--train-parallel", "2")
    ck = tmp_path / "run.ck"
    one = calibrate_json(*common, "--checkpoint", str(ck), "--out", str(tmp_path / "one.json"))
    nets = tmp_path / "run.ck.nets"
    files = sorted(p.name for p in nets.iterdir())
    assert one["restored_networks"] == [] and one["refused_network_files"] == []
    assert "member-1.net" in files and "member-2.net" in files, files
    inputs = [f for f in files if f.startswith("inputs-")]
    assert len(inputs) >= len(one["branch_inputs"]["candidates"]) - 1 >= 2, (files, one["branch_inputs"])
    assert all(p.stat().st_size < 2_000_000 for p in nets.iterdir()), "network files carry no data"
    (nets / "member-2.net").unlink()
    (nets / inputs[-1]).unlink()
    (nets / "inputs-1.net").write_bytes(b"not a network")
    two = calibrate_json(*common, "--resume", str(ck), "--out", str(tmp_path / "two.json"))
    assert two["target"]["accumulated"] == 0 and two["target_samples"] == one["target_samples"]
    assert sorted(two["restored_networks"]) == sorted(set(files) - {"member-2.net", inputs[-1], "inputs-1.net"})
    assert len(two["refused_network_files"]) == 1 and "inputs-1.net" in two["refused_network_files"][0]
    assert "\n" not in two["refused_network_files"][0]
    assert one["branch_inputs"] == two["branch_inputs"] and one["branch_outputs"] == two["branch_outputs"]
    assert one["member_best"] == two["member_best"]
    a = json.loads((tmp_path / "one.json").read_text())
    b = json.loads((tmp_path / "two.json").read_text())
    assert a["layers"] == b["layers"] and a["skip"] == b["skip"]
    assert one["verification"] == two["verification"]
    # The files retrained are written again: a further resume restores every network.
    three = calibrate_json(*common, "--resume", str(ck), "--out", str(tmp_path / "three.json"))
    assert sorted(three["restored_networks"]) == files and three["refused_network_files"] == []
    assert json.loads((tmp_path / "three.json").read_text())["layers"] == a["layers"]


def test_parallel_training_gives_the_same_map_and_choices(tmp_path):
    """polar-halfcheetah, tiny budget, `auto` inputs and outputs and 3 members:
    `--train-parallel 2` trains the candidates and members two at a time on their own
    threads. Every network is a deterministic function of its data and configuration, so
    the choices, their held-out losses and the map's weights must be bit-identical."""
    common = ("--task", "polar-halfcheetah", "--method", "mlp", "--sequences", "40", "--rollouts", "6",
              "--source-rollouts", "6", "--hidden", "32", "--epochs", "40", "--final-epochs", "40",
              "--batch-sequences", "10", "--idle-ms", "0", "--device", "cpu", "--verify-rollouts", "16",
              "--branch-inputs", "auto", "--branch-outputs", "auto", "--branch-margin", "1", "--ensemble", "3")
    one = calibrate_json(*common, "--out", str(tmp_path / "one.json"))
    two = calibrate_json(*common, "--train-parallel", "2", "--out", str(tmp_path / "two.json"))
    assert one["branch_inputs"] == two["branch_inputs"] and one["branch_outputs"] == two["branch_outputs"]
    assert len(one["branch_inputs"]["candidates"]) >= 3
    assert one["member_best"] == two["member_best"] and len(one["member_best"]) == 3
    a = json.loads((tmp_path / "one.json").read_text())
    b = json.loads((tmp_path / "two.json").read_text())
    assert a["layers"] == b["layers"] and a["skip"] == b["skip"]
    assert one["verification"] == two["verification"]
    # --head-threads changes only libtorch's thread count for the head network after
    # sampling: a reduction order, so the same choices and a map equal to rounding.
    head = calibrate_json(*common, "--train-parallel", "2", "--head-threads", "2", "--out", str(tmp_path / "h.json"))
    assert (one["threads"], head["threads"]) == ({"train": 1, "head": 1, "parallel": 1}, {"train": 1, "head": 2, "parallel": 2})
    assert head["branch_inputs"]["inputs"] == one["branch_inputs"]["inputs"]
    assert head["branch_outputs"]["outputs"] == one["branch_outputs"]["outputs"]
    h = json.loads((tmp_path / "h.json").read_text())
    for la, lh in zip(a["layers"], h["layers"]):
        np.testing.assert_allclose(np.array(lh["w"]), np.array(la["w"]), rtol=0, atol=1e-3)
    assert abs(head["verification"]["relative_rms"] - one["verification"]["relative_rms"]) < 1e-3
