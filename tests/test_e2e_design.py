"""End-to-end `--actions design`: sequences searched on the real source simulator (real
MuJoCo, real iceoryx2, real faer), then a normal LUMOS-LIN calibration of the target."""

from __future__ import annotations

import json
import os
import shutil
import subprocess

import pytest

from _helpers import BIN, assert_balanced, calibrate_json, lumos, one_line_error

# rotated-swimmer: d = 8, H = 40; small enough for the 2-core test machine.
BUDGET = ["--task", "rotated-swimmer", "--rollouts", "200", "--source-rollouts", "1000",
          "--horizon", "40", "--seed", "3"]


def test_design_calibrates_and_reports_its_cost_apart_from_target_samples(tmp_path):
    r = calibrate_json(*BUDGET, "--actions", "design", "--design-budget", "400",
                       "--design-population", "8", "--design-rollouts", "4",
                       "--out", str(tmp_path / "d.json"))
    d = r["design"]
    assert r["actions"] == "design" and d["criterion"] == "min-eig"
    # The design spends source rollouts only, within its budget: 4 baseline + 12
    # generations of 8 x 4 = 388 <= 400.
    assert d["target_samples"] == 0
    assert d["source_rollouts"] == 4 + 12 * 8 * 4 and d["source_rollouts"] <= d["budget_rollouts"]
    assert d["source_samples"] == d["source_rollouts"] * 40
    assert d["generations"] == 12 and d["stopped_by"] == "budget"
    # ...and none of it is in the calibration's own counts.
    assert r["target_samples"] == 200 * 40 and r["target"]["rollouts"] == 200
    assert r["source_samples"] == 1000 * 40
    assert_balanced(r)
    # The search keeps the seeded random sequence as its incumbent: never worse on its own
    # evaluations, and on this budget clearly better.
    assert d["designed"]["rank"] == d["random"]["rank"] == 9
    assert d["designed"]["value"] > 2 * d["random"]["value"], d
    saved = json.loads((tmp_path / "d.json").read_text())
    assert saved["target_samples"] == r["target_samples"]


def test_design_beats_random_on_the_target_design_under_the_same_cap(tmp_path):
    # A rotation keeps Sigma's spectrum (Sigma_T = G Sigma_S G^T with G orthogonal), so the
    # better source design must show as a larger lambda_min of the *target* fit, measured
    # by the calibration itself on target data the design never saw.
    common = [*BUDGET, "--sequences", "2"]
    rnd = calibrate_json(*common, "--actions", "random", "--out", str(tmp_path / "r.json"))
    des = calibrate_json(*common, "--actions", "design", "--design-budget", "600",
                         "--design-criterion", "logdet", "--design-population", "8",
                         "--design-rollouts", "4", "--out", str(tmp_path / "d.json"))
    assert des["design"]["criterion"] == "logdet"
    assert des["target_samples"] == rnd["target_samples"]
    assert des["lambda_min"] > 2 * rnd["lambda_min"], (des["lambda_min"], rnd["lambda_min"])
    assert des["design"]["designed"]["value"] > des["design"]["random"]["value"]


def test_design_from_the_source_policy_searches_around_its_sequences(tmp_path):
    # --design-start source: the policy's sequence is the incumbent and the centre of the
    # search; its evaluation is part of the design's cost, beside the random baseline's.
    r = calibrate_json(*BUDGET, "--actions", "design", "--design-start", "source",
                       "--design-budget", "400", "--design-population", "8", "--design-rollouts", "4",
                       "--out", str(tmp_path / "s.json"))
    d = r["design"]
    assert d["start"] == "source" and d["spread"] == 0.02 and d["target_samples"] == 0
    # 4 random + 4 anchor baseline rollouts, then (400 - 8) // 32 = 12 generations
    assert d["source_rollouts"] == 8 + 12 * 8 * 4 and d["generations"] == 12
    assert d["candidates"] == 2 + 12 * 8
    assert d["designed"]["rank"] == d["source"]["rank"] == d["random"]["rank"] == 9
    # never below its incumbent, the policy's sequence, on the search's own evaluations
    assert d["designed"]["value"] >= d["source"]["value"] > 0, d
    assert r["target_samples"] == 200 * 40
    assert_balanced(r)
    # a random start reports its own (wide) spread and no anchor score
    m = calibrate_json(*BUDGET, "--actions", "design", "--design-budget", "200", "--design-population", "4",
                       "--design-rollouts", "4", "--design-spread", "0.25", "--out", str(tmp_path / "m.json"))
    assert m["design"]["start"] == "random" and m["design"]["spread"] == 0.25 and "source" not in m["design"]


@pytest.mark.parametrize("flags,needle", [
    (["--actions", "design", "--design-budget", "10"], "--design-budget 10 source rollouts is below one generation"),
    (["--actions", "design", "--design-start", "source", "--design-budget", "36", "--design-population", "8",
      "--design-rollouts", "4"], "x (8 baseline + 8 population x 4 rollouts) = 40"),
    (["--actions", "design", "--design-spread", "0"], "--design-spread must be in (0, 1]"),
    (["--actions", "design", "--design-spread", "1.5"], "--design-spread must be in (0, 1]"),
    (["--design-start", "source"], "--design-* settings need --actions design"),
    (["--actions", "design", "--design-population", "1"], "--design-population must be in 2..=4096"),
    (["--actions", "design", "--design-rollouts", "0"], "--design-rollouts must be in 1..=100000"),
    (["--actions", "design", "--design-secs", "0"], "--design-secs must be in (0, 86400]"),
    (["--design-budget", "100"], "--design-* settings need --actions design"),
    (["--actions", "design", "--design-criterion", "snr-logdet", "--design-rollouts", "1"],
     "--design-criterion snr-logdet estimates noise from the spread over rollouts"),
    (["--actions", "design", "--method", "mlp", "--rollouts", "2", "--design-search", "cem"],
     "--actions design with --method mlp needs --design-search pool"),
    (["--actions", "design", "--design-search", "pool", "--design-start", "source", "--sequences", "3",
      "--design-budget", "48", "--design-rollouts", "8"],
     "a pool of 3 candidates, which leaves nothing to choose for 3 sequence(s): give a budget above 55"),
    (["--actions", "design", "--design-search", "pool", "--design-spread", "0.1"],
     "--design-spread is for --design-search cem"),
    (["--actions", "design", "--design-search", "pool", "--sequences", "3", "--design-budget", "24",
      "--design-rollouts", "8"], "a pool of 3 candidates, which leaves nothing to choose for 3 sequence(s)"),
    (["--design-search", "pool"], "--design-* settings need --actions design"),
])
def test_bad_design_flags(flags, needle):
    line = one_line_error(lumos("calibrate", "--task", "rotated-swimmer", *flags))
    assert needle in line, line


@pytest.mark.parametrize("criterion", ["snr", "snr-logdet"])
def test_noise_criteria_measure_the_rollout_spread_and_improve_on_random(tmp_path, criterion):
    # snr scores the worst signal-to-noise direction, snr-logdet sums ln(1 + g) over all of
    # them; both need the per-rollout spread of each candidate's source sums.
    r = calibrate_json(*BUDGET, "--actions", "design", "--design-criterion", criterion,
                       "--design-budget", "400", "--design-population", "8", "--design-rollouts", "4",
                       "--weights", "noise", "--out", str(tmp_path / "n.json"))
    d = r["design"]
    assert d["criterion"] == criterion and d["target_samples"] == 0
    assert d["designed"]["rank"] == d["random"]["rank"] == 9
    assert d["designed"]["value"] >= d["random"]["value"] and d["designed"]["value"] > 0, d
    assert r["target_samples"] == 200 * 40
    assert_balanced(r)


@pytest.mark.parametrize("field,value,needle", [
    ("design_criterion", '"det"', "min-eig"),
    ("design_start", '"policy"', '"random" or "source"'),
    ("design_search", '"greedy"', '"cem" or "pool"'),
])
def test_bad_design_setting_in_a_config_file(tmp_path, field, value, needle):
    cfg = tmp_path / "c.json"
    cfg.write_text(f'{{"task": "rotated-swimmer", "actions": "design", "{field}": {value}}}')
    line = one_line_error(lumos("calibrate", "--config", str(cfg)))
    assert field in line and needle in line, line


def test_policy_criterion_weighs_with_the_source_policys_state_statistics(tmp_path):
    # --design-criterion policy: 1 / tr(C Sigma^+), C from models/swimmer/obs_norm.json.
    r = calibrate_json(*BUDGET, "--actions", "design", "--design-criterion", "policy",
                       "--design-budget", "400", "--design-population", "8", "--design-rollouts", "4",
                       "--out", str(tmp_path / "p.json"))
    d = r["design"]
    assert d["criterion"] == "policy" and d["target_samples"] == 0
    assert d["policy_statistics"].endswith("models/swimmer/obs_norm.json"), d
    assert d["designed"]["rank"] == d["random"]["rank"] == 9
    # the search improves on the seeded random incumbent by its own measure
    assert d["designed"]["value"] > d["random"]["value"] > 0, d
    assert r["target_samples"] == 200 * 40
    assert_balanced(r)
    # the other criteria do not name a statistics file
    m = calibrate_json(*BUDGET, "--actions", "design", "--design-budget", "200", "--design-population", "4",
                       "--design-rollouts", "4", "--out", str(tmp_path / "m.json"))
    assert "policy_statistics" not in m["design"]


@pytest.mark.parametrize("content,needle", [
    (None, "cannot read the source policy's observation statistics"),
    ("{not json", "not observation statistics with `mean` and `var`"),
    ('{"mean": [0, 0], "var": [1, 1]}', "`mean` has 2 values, the source task observes 8"),
    ('{"mean": [0, 0, 0, 0, 0, 0, 0, 0], "var": [1, 1, 1, -1, 1, 1, 1, 1]}', "policy state variance"),
])
def test_policy_criterion_with_bad_statistics_fails_before_any_target_sample(tmp_path, content, needle):
    import shutil

    from _helpers import ROOT
    models = tmp_path / "models"
    shutil.copytree(ROOT / "models/tasks", models / "tasks")
    shutil.copytree(ROOT / "models/swimmer", models / "swimmer")
    stats = models / "swimmer/obs_norm.json"
    if content is None:
        stats.unlink()
    else:
        stats.write_text(content)
    res = lumos("calibrate", *BUDGET, "--actions", "design", "--design-criterion", "policy",
                "--design-budget", "400", "--design-population", "8", "--design-rollouts", "4",
                "--out", str(tmp_path / "p.json"),
                env={"LUMOS_MODELS_DIR": str(models), "LUMOS_TASKS_DIR": str(models / "tasks")})
    line = one_line_error(res)
    assert "--design-criterion policy" in line and str(stats) in line and needle in line, line
    assert not (tmp_path / "p.json").exists()


def test_pool_search_picks_lin_sequences_from_seeded_random_candidates(tmp_path):
    # --design-search pool: 80 / 4 = 20 candidates evaluated once, 4 picked greedily; the
    # pool's first 4 are --actions random's sequences, so the random plan is the baseline.
    common = [*BUDGET, "--sequences", "4"]
    r = calibrate_json(*common, "--actions", "design", "--design-search", "pool", "--design-criterion", "logdet",
                       "--design-budget", "80", "--design-rollouts", "4", "--out", str(tmp_path / "p.json"))
    d = r["design"]
    assert d["search"] == "pool" and d["generations"] == 0 and d["candidates"] == 20
    assert d["source_rollouts"] == 80 and d["source_samples"] == 80 * 40 and d["target_samples"] == 0
    assert 0 <= d["kept_random"] <= 4
    assert d["designed"]["rank"] == d["random"]["rank"] == 9
    assert d["designed"]["value"] > d["random"]["value"], d
    assert r["target_samples"] == 4 * 200 * 40 and r["target"]["rollouts"] == 4 * 200
    assert_balanced(r)
    # The better source design shows on the target fit, as for the CEM.
    rnd = calibrate_json(*common, "--actions", "random", "--out", str(tmp_path / "r.json"))
    assert r["lambda_min"] > rnd["lambda_min"], (r["lambda_min"], rnd["lambda_min"])


def test_pool_design_for_lumos_counts_its_source_rollouts_apart(tmp_path):
    # LUMOS (--method mlp) with --actions design: a pool search by default, its budget
    # 4 candidates per sequence unless given; the criterion scores the skip's equations.
    r = calibrate_json("--task", "polar-halfcheetah", "--method", "mlp", "--actions", "design",
                       "--design-criterion", "snr", "--design-rollouts", "4", "--sequences", "20",
                       "--rollouts", "2", "--source-rollouts", "2", "--epochs", "3", "--final-epochs", "3",
                       "--verify-rollouts", "0", "--seed", "1", "--out", str(tmp_path / "m.json"))
    d = r["design"]
    assert r["actions"] == "design" and d["search"] == "pool" and d["criterion"] == "snr"
    assert d["budget_rollouts"] == 4 * 20 * 4 and d["candidates"] == 80
    assert d["source_rollouts"] == 320 and d["source_samples"] == 320 * 17 and d["target_samples"] == 0
    assert d["designed"]["rank"] == d["random"]["rank"] == 18
    assert d["designed"]["value"] > d["random"]["value"] > 0, d
    # The calibration's own counts are the plan's: 20 sequences x 2 rollouts x H = 17.
    assert r["target_samples"] == 20 * 2 * 17 and r["target_rollouts"] == 40
    assert r["source_samples"] == 20 * 2 * 17
    assert (tmp_path / "m.json").exists()


def test_a_pool_design_is_the_same_on_one_core_as_on_all(tmp_path):
    # faer runs each score on one thread during a design (the search parallelises over
    # candidates), so the rounding, and with it every near-tie of the greedy, does not depend
    # on the core count. The Ant's 107 unknowns are large enough for faer to have
    # parallelised each score, and a design of this size differed between 1 and 2 cores
    # before (session 24: random plan's snr 0.0020023383947627 on one core, ...7359 on two).
    if shutil.which("taskset") is None or (os.cpu_count() or 1) < 2:
        pytest.skip("needs taskset and at least 2 cores")
    args = ["--task", "rotated-ant", "--actions", "design", "--design-search", "pool", "--design-criterion", "snr",
            "--design-budget", "120", "--design-rollouts", "4", "--sequences", "10", "--rollouts", "2",
            "--source-rollouts", "2", "--seed", "0", "--sims", "1", "--json"]
    plans = []
    for pin in (["taskset", "-c", "0"], []):
        plan = tmp_path / f"plan{len(plans)}.json"
        res = subprocess.run([*pin, str(BIN), "calibrate", *args, "--save-actions", str(plan),
                              "--out", str(tmp_path / "m.json")], capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr
        plans.append((json.loads(res.stdout)["design"], json.loads(plan.read_text())))
    (d1, p1), (d2, p2) = plans
    assert p1["fingerprint"] == p2["fingerprint"] and p1["sequences"] == p2["sequences"]
    assert d1["designed"] == d2["designed"] and d1["random"] == d2["random"]


def test_a_pool_of_source_policy_sequences_keeps_the_policys_plan_as_its_incumbent(tmp_path):
    # --design-start source with a pool: the candidates are the source policy's own
    # sequences (those of --actions source, from more initial states); the greedy picks by
    # the criterion and never falls below --actions source's plan on its own evaluations.
    # The random plan is scored too, as the CEM's source start does.
    common = [*BUDGET, "--sequences", "3"]
    src_plan = tmp_path / "source.json"
    calibrate_json(*common, "--actions", "source", "--save-actions", str(src_plan), "--out", str(tmp_path / "s.json"))
    plan = tmp_path / "design.json"
    r = calibrate_json(*common, "--actions", "design", "--design-search", "pool", "--design-start", "source",
                       "--design-criterion", "logdet", "--design-budget", "60", "--design-rollouts", "4",
                       "--save-actions", str(plan), "--out", str(tmp_path / "d.json"))
    d = r["design"]
    # 60 / 4 = 15 evaluations: 12 policy candidates and the 3 random plan's sequences.
    assert d["search"] == "pool" and d["start"] == "source" and d["candidates"] == 12 and d["spread"] == 0
    assert d["source_rollouts"] == 60 and d["target_samples"] == 0
    assert d["designed"]["value"] >= d["source"]["value"], d
    assert "value" in d["random"] and 0 <= d["kept_random"] <= 3
    assert r["target_samples"] == 3 * 200 * 40
    assert_balanced(r)
    # The pool's first 3 are --actions source's plan: kept ones are those very sequences.
    chosen, anchors = json.loads(plan.read_text())["sequences"], json.loads(src_plan.read_text())["sequences"]
    assert sum(s in anchors for s in chosen) == d["kept_random"]
    assert d["kept_random"] < 3 or d["designed"] == d["source"]
