"""The non-linear targets: polar-halfcheetah, polar-ant (raw polar coordinates) and
pixelcartpole (offscreen-rendered frame differences). Rendering here is a few hundred
40 x 60 frames (well under a second of llvmpipe time)."""

from __future__ import annotations

import json

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from lumos_bridge import pixel, tasks
from lumos_bridge.gym_adapter import env_seed
from lumos_bridge.sources import autoreset_seed, gym_asset
from lumos_bridge.tasks import TaskError, make_simulator, true_undo

POLAR = {"polar-halfcheetah": (17, [[11, 12]]), "polar-ant": (105, [[16, 17]])}


def one_line(e: pytest.ExceptionInfo) -> str:
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_nonlinear_tasks_are_registered():
    names = tasks.task_names()
    for name, (d, pairs) in POLAR.items():
        info = tasks.task_info(name)
        assert name in names and info["family"] == "polar"
        assert info["obs_dim"] == info["source_obs_dim"] == d
        assert info["params"]["polar_pairs"] == info["ground_truth"]["pairs"] == pairs
        assert "ground_truth_undo" not in info
    info = tasks.task_info("pixelcartpole")
    assert (info["family"], info["source"], info["obs_dim"], info["source_obs_dim"],
            info["act_dim"]) == ("pixel", "invertedpendulum-masked", 2400, 2, 1)
    assert info["ground_truth"]["kind"] == "pixel"
    assert tasks.check_task_files(tasks.tasks_dir()) == []


def test_polar_indices_are_the_named_gymnasium_joints():
    # HalfCheetah obs = qpos[1:] (8) + qvel (9): a joint's velocity sits at 8 + its dof
    m = mujoco.MjModel.from_xml_path(gym_asset("half_cheetah.xml"))
    dof = {m.joint(j).name: int(m.jnt_dofadr[j]) for j in range(m.njnt)}
    assert [8 + dof["bthigh"], 8 + dof["bshin"]] == POLAR["polar-halfcheetah"][1][0]
    # Ant obs = qpos[2:] (13) + qvel (14) + ...: the free joint's angular velocity is qvel[3:6]
    m = mujoco.MjModel.from_xml_path(gym_asset("ant.xml"))
    root = int(m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "root")])
    assert m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    assert [13 + root + 3, 13 + root + 4] == POLAR["polar-ant"][1][0]


def test_polar_transform_values():
    t = tasks.make_transform(tasks.task_info("polar-halfcheetah"))
    x = np.arange(17.0)
    x[11], x[12] = 3.0, -4.0
    y = t(x)
    assert y[11] == 5.0 and y[12] == pytest.approx(np.arctan2(-4.0, 3.0), abs=1e-15)
    np.testing.assert_array_equal(np.delete(y, [11, 12]), np.delete(x, [11, 12]))
    x[11], x[12] = -1.0, -1e-300  # theta stays in [-pi, pi]
    assert -np.pi <= t(x)[12] <= np.pi
    with pytest.raises(TaskError) as e:
        tasks.ground_truth_undo(tasks.task_info("polar-ant"))
    assert "not a matrix" in one_line(e)


@pytest.mark.parametrize("name", list(POLAR))
def test_polar_round_trip_against_the_source(name):
    info = tasks.task_info(name)
    src = make_simulator(name, "source", 1)
    tgt = make_simulator(name, "target", 1)
    rng = np.random.default_rng(11)
    acts = rng.uniform(src.act_low, src.act_high, (7, src.act_dim))
    seeds = [(5, i) for i in range(3)]
    phi_s = src.open_loop(acts, seeds, 8)
    phi_t = tgt.open_loop(acts, seeds, 8)
    assert phi_t.shape == (8, 3, info["obs_dim"])
    np.testing.assert_array_equal(phi_t, tgt.open_loop(acts, seeds, 8))  # deterministic
    assert not np.array_equal(phi_t, tgt.open_loop(acts, [(6, i) for i in range(3)], 8))
    np.testing.assert_array_equal(phi_t, tasks.make_transform(info)(phi_s))
    (i, j), = info["params"]["polar_pairs"]
    r, theta = phi_t[..., i], phi_t[..., j]
    assert (r >= 0).all() and (np.abs(theta) <= np.pi).all() and np.ptp(theta) > 0.5
    back = true_undo(name, phi_t)
    np.testing.assert_allclose(back, phi_s, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(np.delete(phi_t, [i, j], -1), np.delete(phi_s, [i, j], -1))
    src.close()
    tgt.close()


def test_polar_closed_loop_and_final_obs():
    name = "polar-halfcheetah"
    tgt, src = make_simulator(name, "target", 1), make_simulator(name, "source", 1)
    seeds = [(1,), (2,)]
    np.testing.assert_allclose(true_undo(name, tgt.reset(seeds)), src.reset(seeds), atol=1e-12)
    a = np.random.default_rng(0).uniform(-1, 1, (5, 2, 6))
    for k in range(5):
        o1, r1, _, _ = tgt.step(a[k])
        o2, r2, _, _ = src.step(a[k])
        np.testing.assert_allclose(true_undo(name, o1), o2, atol=1e-12)
        np.testing.assert_allclose(true_undo(name, tgt.final_obs), src.final_obs, atol=1e-12)
        np.testing.assert_array_equal(r1, r2)
    tgt.close()
    src.close()


# -- pixelcartpole ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def pix():
    sim = make_simulator("pixelcartpole", "target", 1)
    yield sim
    sim.close()


def test_pixel_shapes_determinism_and_first_obs(pix):
    assert (pix.obs_dim, pix.act_dim, pix.source) == (2400, 1, "invertedpendulum-masked")
    acts = np.random.default_rng(2).uniform(-3, 3, (5, 1))
    seeds = [(7, i) for i in range(4)]
    obs = pix.open_loop(acts, seeds, 6)
    assert obs.shape == (6, 4, 2400) and obs.dtype == np.float64
    assert np.isfinite(obs).all() and np.abs(obs).max() <= 1.0
    np.testing.assert_array_equal(obs, pix.open_loop(acts, seeds, 6))
    np.testing.assert_array_equal(obs[:, 1:3], pix.open_loop(acts, seeds[1:3], 6))  # per world
    assert not np.array_equal(obs, pix.open_loop(acts, [(8, i) for i in range(4)], 6))
    # obs[t] = F(s_t) - F(s_{t-1}); obs[0] = F(s_0) - F(qpos_0 - dt qvel_0), rebuilt here
    full = make_simulator("invertedpendulum", "source", 1).open_loop(acts, seeds, 6)
    r = pix.renderer
    f = np.stack([r.render(full[t, :, :2]) for t in range(6)])
    f_before = r.render(full[0, :, :2] - 0.04 * full[0, :, 2:])
    np.testing.assert_array_equal(obs[1:], (f[1:] - f[:-1]).reshape(5, 4, 2400))
    np.testing.assert_array_equal(obs[0], (f[0] - f_before).reshape(4, 2400))
    # the states behind the pixels are the source task's, seed for seed
    src = make_simulator("pixelcartpole", "source", 1)
    pix.open_loop(acts, seeds, 6)
    np.testing.assert_array_equal(pix.last_source_obs, src.open_loop(acts, seeds, 6))
    src.close()


def test_pixel_frames_follow_the_state(pix):
    r = pix.renderer
    upright = r.render(np.array([[0.0, 0.0]]))[0]
    assert upright.shape == (40, 60) and 0.3 < upright.max() <= 1.0
    # the camera is on the cart: the cart sits at the centre, the pole above it
    cols = np.flatnonzero(upright[:15].max(axis=0) > 0.2)
    assert cols.size and abs(cols.mean() - 29.5) < 2
    np.testing.assert_array_equal(pixel.frame_difference(upright, r.render(np.zeros((1, 2)))[0]),
                                  np.zeros(2400))
    tilted = r.render(np.array([[0.0, 0.15]]))[0]
    moved = r.render(np.array([[0.4, 0.0]]))[0]  # the rail's end comes into view
    assert np.abs(tilted - upright).sum() > 5 and np.abs(moved - upright).sum() > 1
    # a push: the cart accelerates, the pole swings, the difference frames light up
    seeds = [(3, 0)]
    still = pix.open_loop(np.zeros((4, 1)), seeds, 5)
    pushed = pix.open_loop(np.full((4, 1), 3.0), seeds, 5)
    np.testing.assert_array_equal(still[0], pushed[0])
    assert np.abs(pushed[1:]).sum() > 10 * max(np.abs(still[1:]).sum(), 1e-3)


def test_pixel_supersampling_pools_to_the_same_picture(pix):
    import copy

    render = copy.deepcopy(tasks.task_info("pixelcartpole")["params"]["render"])
    assert render["supersample"] == 1
    render["supersample"] = 2
    fine = pixel.PixelRenderer(render)
    q = np.array([[0.0, 0.0], [0.3, 0.12]])
    a, b = fine.render(q), pix.renderer.render(q)
    fine.close()  # frees its GL objects in its own context, not in the current one (pix's)
    np.testing.assert_array_equal(pix.renderer.render(q), b)
    assert a.shape == b.shape == (2, 40, 60) and 0.0 <= a.min() and a.max() <= 1.0
    assert not np.array_equal(a, b) and np.abs(a - b).mean() < 0.01


def test_pixel_closed_loop_auto_reset(pix):
    seeds = [(4, 0), (4, 1)]
    acts = np.zeros((6, 1))
    ref = pix.open_loop(acts, seeds, 7)
    np.testing.assert_array_equal(pix.reset(seeds), ref[0])
    for t in range(6):
        o, rew, te, tr = pix.step(np.zeros((2, 1)))
        assert not (te | tr).any()
        np.testing.assert_array_equal(o, ref[t + 1])
        np.testing.assert_array_equal(pix.final_obs, ref[t + 1])
        assert (rew == 1.0).all()
    # push until the pole falls: the done row starts the next episode (obs[0] convention)
    for _ in range(200):
        o, _, te, _ = pix.step(np.array([[3.0], [0.0]]))
        if te.any():
            break
    assert te[0] and not te[1]
    other = make_simulator("pixelcartpole", "target", 1)
    np.testing.assert_array_equal(o[0], other.reset([autoreset_seed(seeds[0], 1)])[0])
    other.close()
    assert not np.array_equal(pix.final_obs[0], o[0]) and np.abs(pix.final_obs[0]).sum() > 0


# -- bad input ----------------------------------------------------------------------------

def test_bad_frames_and_states(pix):
    good = np.zeros((2, 40, 60))
    with pytest.raises(TaskError) as e:
        pixel.frame_difference(np.zeros((2, 39, 60)), good)
    assert "(39, 60), expected (40, 60)" in one_line(e)
    with pytest.raises(TaskError) as e:
        pixel.frame_difference(np.zeros(2400), good)
    assert "expected (40, 60)" in one_line(e)
    nan = good.copy()
    nan[1, 5, 7] = np.nan
    with pytest.raises(TaskError) as e:
        pixel.frame_difference(good, nan)
    assert "previous frames: non-finite pixels in 1 frame(s) (first at flat index 1)" in one_line(e)
    with pytest.raises(TaskError) as e:
        pix.renderer.render(np.array([[0.0, 0.0], [np.nan, 0.1]]))
    assert "world 1: non-finite state" in one_line(e)
    with pytest.raises(TaskError) as e:
        pix.renderer.render(np.zeros((3, 4)))
    assert "expected (n, 2)" in one_line(e)


def test_bad_nonlinear_calls(tmp_path, monkeypatch):
    with pytest.raises(TaskError) as e:
        true_undo("pixelcartpole", np.zeros((3, 2400)))
    assert "no closed form" in one_line(e)
    with pytest.raises(TaskError) as e:
        true_undo("polar-ant", np.zeros((3, 17)))
    assert "(3, 17), expected (..., 105)" in one_line(e)
    for role in ("target", "source"):  # at once, before any warp model is built
        with pytest.raises(TaskError) as e:
            make_simulator("pixelcartpole", role, 1, backend="warp")
        assert "not supported for pixel tasks" in one_line(e)
    with pytest.raises(TaskError) as e:
        tasks.make_transform(tasks.task_info("pixelcartpole"))
    assert "not an observation transform" in one_line(e)
    # task files: the field is named
    monkeypatch.setenv("LUMOS_TASKS_DIR", str(tmp_path))
    cases = [
        ("polar-halfcheetah", lambda d: d["params"].update(polar_pairs=[[11, 17]]), "params.polar_pairs"),
        ("polar-halfcheetah", lambda d: d["ground_truth"].update(pairs=[[12, 11]]), "ground_truth.pairs"),
        ("polar-ant", lambda d: d.pop("ground_truth"), "'ground_truth': missing"),
        ("polar-ant", lambda d: d["ground_truth"].update(kind="pixel"), "'ground_truth'"),
        ("pixelcartpole", lambda d: d["params"]["render"].update(height=39), "image 39x60"),
        ("pixelcartpole", lambda d: d.update(obs_dim=2401), "'obs_dim'"),
    ]
    for name, mutate, words in cases:
        bad = tasks.generate_task_info(name)
        mutate(bad)
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(bad))
        with pytest.raises(TaskError) as e:
            tasks.task_info(name)
        assert str(path) in one_line(e) and words in str(e.value), str(e.value)


# -- a user's own polar env through the Gymnasium adapter ---------------------------------
# The adapter wraps a user's Gymnasium env as a target (it does not wrap the built-in
# targets, linear or not). A polar HalfCheetah written as a plain ObservationWrapper goes
# through it unchanged, and the task's true undo gives Gymnasium's own observations back.

class _Polar(gym.ObservationWrapper):
    def __init__(self, env):
        super().__init__(env)
        self._t = tasks.make_transform(tasks.task_info("polar-halfcheetah"))

    def observation(self, observation):
        return self._t(observation)


def make_polar_env():
    return _Polar(gym.make("HalfCheetah-v5"))


def test_user_polar_env_through_the_gym_adapter():
    target_env = f"{__name__}:make_polar_env"
    tgt = make_simulator("user-polar", "target", 1, target_env=target_env, source="halfcheetah")
    assert tgt.obs_dim == 17
    acts = np.random.default_rng(3).uniform(-1, 1, (6, 6))
    seeds = [(2, 0), (2, 1)]
    obs = tgt.open_loop(acts, seeds, 7)
    for k, s in enumerate(seeds):
        env = gym.make("HalfCheetah-v5")
        o, _ = env.reset(seed=env_seed(s))
        ref = np.array([o] + [env.step(a)[0] for a in acts])
        np.testing.assert_allclose(true_undo("polar-halfcheetah", obs[:, k]), ref, atol=1e-12)
        env.close()
    tgt.close()


def test_polar_on_the_warp_backend(monkeypatch):
    # a pure observation transform: the warp source's observations, transformed on the host
    pytest.importorskip("mujoco_warp")
    monkeypatch.setenv("LUMOS_WARP_DEVICE", "cpu")
    name = "polar-halfcheetah"
    tgt = make_simulator(name, "target", 1, backend="warp")
    assert type(tgt.base).__name__ == "WarpSimulator"  # its source: one warp model, not two
    acts = np.random.default_rng(4).uniform(-1, 1, (3, 6))
    seeds = [(9, i) for i in range(2)]
    phi_t, phi_s = tgt.open_loop(acts, seeds, 4), tgt.base.open_loop(acts, seeds, 4)
    assert phi_t.shape == (4, 2, 17)
    np.testing.assert_allclose(true_undo(name, phi_t), phi_s, rtol=1e-12, atol=1e-12)
    tgt.close()


# -- through the real runtime ---------------------------------------------------------------

@pytest.mark.parametrize("name", ["polar-halfcheetah", "pixelcartpole"])
def test_lumos_calibrate_drives_the_new_targets(name, tmp_path):
    # the real binary, simulator processes and iceoryx2: the runtime needs no change to
    # sample these targets (the linear fit itself is meaningless here: only the samples count)
    import os
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    binary = Path(os.environ.get("LUMOS_BIN", root / "target/release/lumos"))
    if not binary.exists():
        pytest.skip(f"{binary} not built (make build)")
    res = subprocess.run([str(binary), "calibrate", "--task", name, "--rollouts", "16",
                          "--horizon", "6", "--sims", "1", "--json",
                          "--out", str(tmp_path / "map.json")],
                         capture_output=True, text=True, timeout=300, cwd=root)
    assert res.returncode == 0, res.stderr
    rep = json.loads(res.stdout)
    assert (rep["d_t"], rep["d_s"]) == (tasks.task_info(name)["obs_dim"],
                                        tasks.task_info(name)["source_obs_dim"])
    for role in ("target", "source_accounting"):
        acc = rep[role]
        assert acc["sent"] == acc["received"] == acc["accumulated"] == 16 * 6, (role, acc)


# -- the scripts, with a tiny budget --------------------------------------------------------

@pytest.mark.parametrize("script, args, words", [
    ("bench_render.py", ["--worlds", "4", "--repeats", "1", "--horizon", "2"],
     "same frames: True"),
    ("pixel_upper_bound.py", ["--worlds", "2", "--steps", "3", "--epochs", "1", "--seeds", "0",
                              "--episodes", "1", "--max-steps", "3"], "held-out R2"),
    ("pixel_upper_bound.py", ["--worlds", "2", "--steps", "4", "--epochs", "1", "--seeds", "0",
                              "--hidden", "3;4,2", "--sizes", "4,8", "--dagger", "1",
                              "--dagger-steps", "2", "--episodes", "1", "--max-steps", "3"],
     "round 1"),
])
def test_script_smoke(script, args, words, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "out.json"
    res = subprocess.run([sys.executable, str(root / "sim_bridge/scripts" / script), *args,
                          "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert words in res.stdout and json.loads(out.read_text())


def test_pixel_map_error_measures_a_calibrated_pixel_map(tmp_path):
    # a tiny LUMOS pixel map from the real runtime, then the verification script on it: both
    # drives run, and the truth drive's true angle spread is the balanced pole's (small)
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    binary = Path(os.environ.get("LUMOS_BIN", root / "target/release/lumos"))
    if not binary.exists():
        pytest.skip(f"{binary} not built (make build)")
    m = tmp_path / "pixel.map.json.gz"
    res = subprocess.run([str(binary), "calibrate", "--task", "pixelcartpole", "--method", "mlp",
                          "--sequences", "6", "--rollouts", "3", "--source-rollouts", "2",
                          "--epochs", "5", "--sims", "1", "--device", "cpu", "--out", str(m)],
                         capture_output=True, text=True, timeout=300, cwd=root)
    assert res.returncode == 0, res.stderr
    for drive in ("truth", "lifted"):
        out = tmp_path / f"{drive}.json"
        res = subprocess.run([sys.executable, str(root / "sim_bridge/scripts/pixel_map_error.py"),
                              "--undo", str(m), "--drive", drive, "--worlds", "2", "--steps", "20",
                              "--out", str(out)], capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr
        rep = json.loads(out.read_text())
        assert rep["samples"] == sum(rep["steps"]) > 0
        assert set(rep["components"]) == {"angle", "angvel"}
        if drive == "truth":
            assert rep["steps"] == [20, 20]
            assert rep["components"]["angle"]["true_std"] < 0.05
    # a map of another task is refused with a one-line error naming the file
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"task": "polar-ant"}))
    res = subprocess.run([sys.executable, str(root / "sim_bridge/scripts/pixel_map_error.py"),
                          "--undo", str(other)], capture_output=True, text=True, timeout=120)
    assert res.returncode != 0 and "expected pixelcartpole" in res.stderr
    assert "Traceback" not in res.stderr
