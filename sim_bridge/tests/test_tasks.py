"""Targets, task files, make_simulator and the user-env adapter."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from lumos_bridge import tasks
from lumos_bridge.examples import user_target
from lumos_bridge.gym_adapter import env_seed
from lumos_bridge.tasks import TaskError, make_simulator

TARGETS = [n for n in tasks.task_names() if n.split("-")[0] in ("rotated", "fusion")]
EXPECTED_DIMS = {"rotated-swimmer": 8, "rotated-halfcheetah": 17, "rotated-walker2d": 17,
                 "rotated-ant": 105, "fusion-swimmer": 80, "fusion-halfcheetah": 170,
                 "fusion-walker2d": 170, "fusion-ant": 1050}
USER_ENV = "lumos_bridge.examples.user_target:make_env"


def test_task_names():
    names = tasks.task_names()
    assert sorted(TARGETS) == sorted(EXPECTED_DIMS)
    for s in ("swimmer", "halfcheetah", "walker2d", "ant", "invertedpendulum",
              "invertedpendulum-masked"):
        assert s in names
    for name, d in EXPECTED_DIMS.items():
        assert tasks.task_info(name)["obs_dim"] == d


@pytest.mark.parametrize("name", tasks.task_names())
def test_task_file_on_disk_equals_generated(name):
    path = tasks.tasks_dir() / f"{name}.json"
    assert path.read_text() == tasks.render_task_json(tasks.generate_task_info(name))
    assert tasks.task_info(name) == json.loads(path.read_text())


# the non-linear targets (polar, pixel) have no matrix: sim_bridge/tests/test_tasks_nonlinear.py
LINEAR = [n for n in tasks.task_names()
          if tasks.generate_task_info(n)["family"] not in tasks.NONLINEAR_FAMILIES]


@pytest.mark.parametrize("name", LINEAR)
def test_transform_then_ground_truth_undo_is_identity(name):
    info = tasks.task_info(name)
    t = tasks.make_transform(info)
    a, b = tasks.ground_truth_undo(info)
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 3.0, (4, 3, info["source_obs_dim"]))  # any leading batch shape
    y = t(x)
    assert y.shape == (4, 3, info["obs_dim"])
    np.testing.assert_allclose(y @ a.T + b, x, rtol=0, atol=1e-9)
    # on real observations, through the simulators of both roles
    src = make_simulator(name, "source", 1)
    tgt = make_simulator(name, "target", 1)
    acts = rng.uniform(src.act_low, src.act_high, (5, src.act_dim))
    seeds = [(3, i) for i in range(2)]
    phi_s = src.open_loop(acts, seeds, 6)
    phi_t = tgt.open_loop(acts, seeds, 6)
    assert phi_s.shape[-1] == info["source_obs_dim"] and phi_t.shape[-1] == info["obs_dim"]
    np.testing.assert_allclose(phi_t, t(phi_s), rtol=0, atol=0)
    np.testing.assert_allclose(phi_t @ a.T + b, phi_s, rtol=0, atol=1e-9)
    src.close()
    tgt.close()


def test_rotated_definitions():
    t = tasks.make_transform(tasks.task_info("rotated-halfcheetah"))
    x = np.zeros(17)
    x[8], x[9] = 1.0, 0.0
    y = t(x)
    np.testing.assert_allclose(y[[8, 9]], [np.sqrt(0.5), np.sqrt(0.5)], atol=1e-15)
    assert y[1] == pytest.approx(np.pi / 4)
    t = tasks.make_transform(tasks.task_info("rotated-ant"))
    x = np.zeros(105)
    x[27 + 6 * 12 + 3] = 1.0  # last body's force x
    y = t(x)
    np.testing.assert_allclose(y[27 + 6 * 12 + 3: 27 + 6 * 12 + 5], [np.sqrt(0.5)] * 2, atol=1e-15)


@pytest.mark.parametrize("name", [n for n in EXPECTED_DIMS if n.startswith("fusion")])
def test_fusion_weights(name):
    p = tasks.task_info(name)["params"]
    w, c = np.array(p["weights"]), np.array(p["offsets"])
    assert p["sensors"] == 10 and w.shape == c.shape == (10,)
    assert (w > 0).all() and abs(w.sum() - 1.0) < 1e-12 and abs(c.sum()) < 1e-12
    assert 0.1 < c.std() < 2.0


def test_closed_loop_target_and_final_obs():
    sim = make_simulator("rotated-walker2d", "target", 1)
    src = make_simulator("rotated-walker2d", "source", 1)
    t = tasks.make_transform(tasks.task_info("rotated-walker2d"))
    seeds = [(1,), (2,)]
    np.testing.assert_array_equal(sim.reset(seeds), t(src.reset(seeds)))
    a = np.random.default_rng(0).uniform(-1, 1, (30, 2, 6))
    for k in range(30):
        o1, r1, te1, tr1 = sim.step(a[k])
        o2, r2, te2, tr2 = src.step(a[k])
        np.testing.assert_array_equal(o1, t(o2))
        np.testing.assert_array_equal(sim.final_obs, t(src.final_obs))
        np.testing.assert_array_equal(r1, r2)
        assert (te1 == te2).all() and (tr1 == tr2).all()
    sim.close()
    src.close()


# -- errors ---------------------------------------------------------------------------

def one_line(e: pytest.ExceptionInfo) -> str:
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_unknown_task_and_role():
    with pytest.raises(TaskError) as e:
        make_simulator("foo", "source", 1)
    assert "unknown task 'foo'" in one_line(e) and "rotated-swimmer" in str(e.value)
    with pytest.raises(TaskError) as e:
        tasks.task_info("fusion-hopper")
    assert "unknown task" in one_line(e)
    with pytest.raises(TaskError) as e:
        make_simulator("halfcheetah", "critic", 1)
    assert "role" in one_line(e)
    with pytest.raises(TaskError) as e:
        make_simulator("halfcheetah", "source", 0)
    assert "nthreads" in one_line(e)


@pytest.mark.parametrize("target_env, words", [
    ("pkg.module", "malformed target_env"),
    ("a:b:c", "malformed target_env"),
    (":make_env", "malformed target_env"),
    ("nomodule", "malformed target_env"),
    ("nomodule:make_env", "cannot import module 'nomodule'"),
    ("json:make_env", "has no attribute 'make_env'"),
    ("json:__doc__", "is not callable"),
    ("json:dumps", "raised TypeError"),
    ("builtins:dict", "returned dict, not a gymnasium.Env"),
    ("gymnasium.envs.mujoco.swimmer_v5:SwimmerEnv", "does not match source 'halfcheetah'"),
])
def test_bad_target_env(target_env, words):
    with pytest.raises(TaskError) as e:
        make_simulator("user", "target", 1, target_env=target_env, source="halfcheetah")
    assert words in one_line(e)


def test_target_env_needs_a_known_source():
    with pytest.raises(TaskError) as e:
        make_simulator("user", "target", 1, target_env=USER_ENV)
    assert "needs source=" in one_line(e)
    with pytest.raises(TaskError) as e:
        make_simulator("user", "target", 1, target_env=USER_ENV, source="hopper")
    assert "unknown source 'hopper'" in one_line(e)


def test_bad_task_file(tmp_path, monkeypatch):
    info = tasks.generate_task_info("fusion-swimmer")
    monkeypatch.setenv("LUMOS_TASKS_DIR", str(tmp_path))
    path = tmp_path / "fusion-swimmer.json"
    cases = [
        (lambda d: d.pop("obs_dim"), "'obs_dim': missing"),
        (lambda d: d["params"].update(weights=[0.5] * 9), "'params.weights'"),
        (lambda d: d.update(source="hopper"), "'source'"),
        (lambda d: d["ground_truth_undo"]["entries"].append([0, 999, 1.0]),
         "'ground_truth_undo.entries[80]'"),
        (lambda d: d.update(name="fusion-ant"), "'name'"),
    ]
    for mutate, words in cases:
        bad = json.loads(json.dumps(info))
        mutate(bad)
        path.write_text(json.dumps(bad))
        with pytest.raises(TaskError) as e:
            tasks.task_info("fusion-swimmer")
        assert str(path) in one_line(e) and words in str(e.value)
    path.write_text("{not json")
    with pytest.raises(TaskError) as e:
        tasks.task_info("fusion-swimmer")
    assert str(path) in one_line(e) and "not valid JSON" in str(e.value)
    path.unlink()
    with pytest.raises(TaskError) as e:
        tasks.task_info("fusion-swimmer")
    assert "missing" in one_line(e)


# -- the user's own target ------------------------------------------------------------

def test_user_target_env():
    tgt = make_simulator("user", "target", 1, target_env=USER_ENV, source="halfcheetah")
    src = make_simulator("user", "source", 1, target_env=USER_ENV, source="halfcheetah")
    assert (tgt.obs_dim, tgt.act_dim, src.obs_dim, src.act_dim) == (17, 6, 17, 6)
    np.testing.assert_array_equal(tgt.act_low, src.act_low)
    rng = np.random.default_rng(5)
    acts = rng.uniform(-1, 1, (20, 6))
    seeds = [(4, 0), (4, 1), (4, 2)]
    obs = tgt.open_loop(acts, seeds, 21)
    assert obs.shape == (21, 3, 17)
    np.testing.assert_array_equal(obs, tgt.open_loop(acts, seeds, 21))  # envs reused, same
    a_true, b_true = user_target.true_undo()
    for i, s in enumerate(seeds):
        env = gym.make("HalfCheetah-v5")
        o, _ = env.reset(seed=env_seed(s))
        ref = [o] + [env.step(a)[0] for a in acts]
        np.testing.assert_allclose(obs[:, i] @ a_true.T + b_true, np.array(ref), rtol=0, atol=0)
        env.close()
    # closed loop through the adapter
    o0 = tgt.reset([(9, i) for i in range(4)])
    o1, r, te, tr = tgt.step(rng.uniform(-1, 1, (4, 6)))
    assert o0.shape == o1.shape == (4, 17) and r.shape == te.shape == tr.shape == (4,)
    tgt.close()
    src.close()
