"""End-to-end action-plan files: `--save-actions PATH` writes the sequences a run chose
(a design searched on the real source simulator), `--actions-from PATH` spends them again
at another budget, and a LUMOS checkpoint keeps a non-seeded plan beside itself so that a
resume does not search again. Real MuJoCo, real iceoryx2, real faer and tch."""

from __future__ import annotations

import gzip
import json

import pytest

from _helpers import assert_balanced, calibrate_json, lumos, one_line_error

# rotated-swimmer: d = 8, H = 40; small enough for the 2-core test machine.
SHAPE = {"--task": "rotated-swimmer", "--source-rollouts": "400", "--horizon": "40", "--seed": "3", "--sequences": "3"}
BUDGET = [x for kv in SHAPE.items() for x in kv]


def budget(**changed: str) -> list[str]:
    """BUDGET with some flags changed (`horizon="30"` for --horizon 30)."""
    flags = {**SHAPE, **{f"--{k}": v for k, v in changed.items()}}
    return [x for kv in flags.items() for x in kv]
DESIGN = ["--actions", "design", "--design-search", "pool", "--design-criterion", "logdet",
          "--design-budget", "48", "--design-rollouts", "4"]


def load(path):
    raw = path.read_bytes()
    return json.loads(gzip.decompress(raw) if raw[:2] == b"\x1f\x8b" else raw)


def test_a_saved_design_is_spent_again_exactly_and_costs_no_second_search(tmp_path):
    plan = tmp_path / "plan.json.gz"
    first = calibrate_json(*BUDGET, *DESIGN, "--rollouts", "60", "--save-actions", str(plan),
                           "--out", str(tmp_path / "a.json"))
    f = load(plan)
    assert f["format"] == "lumos-actions" and f["plan"] == "design" and f["seed"] == 3
    assert f["source"] == "swimmer" and f["horizon"] == 40 and len(f["sequences"]) == 3
    assert all(len(s) == 40 * f["act_dim"] for s in f["sequences"])
    assert f["design"]["candidates"] == first["design"]["candidates"] == 12
    # The same budget from the file is the same calibration: same sequences, seed and
    # initial states, so the very same map, with no design search of its own.
    again = calibrate_json(*BUDGET, "--actions-from", str(plan), "--rollouts", "60", "--out", str(tmp_path / "b.json"))
    assert again["actions"] == "file" and "design" not in again
    assert again["actions_file"]["plan"] == "design" and again["actions_file"]["fingerprint"] == f["fingerprint"]
    assert again["actions_file"]["design"]["candidates"] == 12
    a, b = load(tmp_path / "a.json"), load(tmp_path / "b.json")
    assert a["a"] == b["a"] and a["b"] == b["b"]
    assert again["target_samples"] == first["target_samples"] == 3 * 60 * 40
    assert_balanced(again)
    # Another budget spends the same sequences.
    more = calibrate_json(*BUDGET, "--actions-from", str(plan), "--rollouts", "120", "--out", str(tmp_path / "c.json"))
    assert more["target_samples"] == 3 * 120 * 40 and more["actions_file"]["fingerprint"] == f["fingerprint"]
    # A plan saved from a file run is the same plan.
    copy = tmp_path / "copy.json"
    calibrate_json(*BUDGET, "--actions-from", str(plan), "--rollouts", "20", "--save-actions", str(copy),
                   "--out", str(tmp_path / "d.json"))
    g = load(copy)
    assert g["sequences"] == f["sequences"] and g["plan"] == "file" and g["design"] == f["design"]


def test_a_plan_that_does_not_fit_the_run_fails_before_any_target_sample(tmp_path):
    plan = tmp_path / "plan.json"
    calibrate_json(*BUDGET, "--rollouts", "10", "--save-actions", str(plan), "--out", str(tmp_path / "a.json"))
    cases = [
        ({"horizon": "30"}, "`horizon` is 40, this run has 30 (--horizon)"),
        ({"sequences": "2"}, "`sequences` is 3 sequences, this run has --sequences 2"),
        ({"task": "rotated-halfcheetah"}, "`source` is \"swimmer\", this run has \"halfcheetah\""),
    ]
    for changed, needle in cases:
        args = [*budget(**changed), "--rollouts", "10", "--actions-from", str(plan), "--out", str(tmp_path / "x.json")]
        res = lumos("calibrate", *args)
        assert needle in one_line_error(res), res.stderr
        assert not (tmp_path / "x.json").exists()
    edited = load(plan)
    edited["sequences"][0][0] = 0.123
    (tmp_path / "edited.json").write_text(json.dumps(edited))
    res = lumos("calibrate", *BUDGET, "--rollouts", "10", "--actions-from", str(tmp_path / "edited.json"))
    assert "edited.json: field `fingerprint`" in one_line_error(res)
    for flags, needle in [
        (["--actions-from", str(tmp_path / "none.json")], "--actions-from " + str(tmp_path / "none.json") + ": no such file"),
        (["--actions", "file"], "--actions file needs --actions-from PATH"),
        (["--actions", "random", "--actions-from", str(plan)], "cannot be combined with --actions random"),
        (["--save-actions", str(tmp_path / "m.json"), "--out", str(tmp_path / "m.json")], "--save-actions"),
    ]:
        res = lumos("calibrate", *BUDGET, "--rollouts", "10", *flags)
        assert needle in one_line_error(res), (flags, res.stderr)


def test_a_lumos_resume_reuses_the_checkpointed_design_instead_of_searching_again(tmp_path):
    common = ["--task", "rotated-swimmer", "--method", "mlp", "--sequences", "6", "--rollouts", "4",
              "--source-rollouts", "8", "--horizon", "9", "--hidden", "16", "--idle-ms", "0", "--device", "cpu",
              "--verify-rollouts", "0", "--seed", "2", "--actions", "design", "--design-rollouts", "2",
              "--design-budget", "48", "--final-epochs", "0"]
    straight = calibrate_json(*common, "--epochs", "60", "--out", str(tmp_path / "a.json"))
    ck = tmp_path / "ck.bin"
    first = calibrate_json(*common, "--epochs", "20", "--checkpoint", str(ck), "--out", str(tmp_path / "b1.json"))
    side = tmp_path / "ck.bin.actions.json.gz"
    assert first["design"]["candidates"] == 24 and side.exists()
    assert load(side)["design"]["candidates"] == 24
    resumed = calibrate_json(*common, "--epochs", "60", "--resume", str(ck), "--out", str(tmp_path / "b2.json"))
    # No second search (the report has no design of its own), the checkpoint's sequences,
    # nothing sampled again, and the very weights of the straight run.
    assert "design" not in resumed and resumed["actions_file"]["path"] == str(side)
    assert resumed["actions_file"]["design"]["candidates"] == 24
    assert resumed["target"]["accumulated"] == 0 and resumed["target_samples"] == straight["target_samples"]
    assert load(tmp_path / "a.json")["layers"] == load(tmp_path / "b2.json")["layers"]
    # A sidecar that is edited (its fingerprint no longer holds) is a one-line error,
    # never a silent new search.
    bad = load(side)
    bad["horizon"] = 8
    bad["sequences"] = [s[: 8 * bad["act_dim"]] for s in bad["sequences"]]
    side.write_bytes(gzip.compress(json.dumps(bad).encode()))
    res = lumos("calibrate", *common, "--epochs", "60", "--resume", str(ck), "--out", str(tmp_path / "b3.json"))
    assert "--resume: action plan" in one_line_error(res, skip_notes=True), res.stderr
