"""The source tasks: Gymnasium MuJoCo v5 tasks, reproduced exactly (observation, reset noise,
reward, termination) so that a backend can simulate them without Gymnasium.

Everything here is vectorised numpy over a leading batch shape. The numbers follow
`gymnasium/envs/mujoco/*_v5.py` (gymnasium 1.4.0) with the default constructor arguments:

| name | gym id | obs | act | frame_skip | reset noise (scale) | obs layout |
|---|---|---|---|---|---|---|
| swimmer | Swimmer-v5 | 8 | 2 | 4 | qpos, qvel uniform (0.1) | qpos[2:], qvel |
| halfcheetah | HalfCheetah-v5 | 17 | 6 | 5 | qpos uniform, qvel normal (0.1) | qpos[1:], qvel |
| walker2d | Walker2d-v5 | 17 | 6 | 4 | qpos, qvel uniform (5e-3) | qpos[1:], clip(qvel, -10, 10) |
| ant | Ant-v5 | 105 | 8 | 5 | qpos uniform, qvel normal (0.1) | qpos[2:], qvel, clip(cfrc_ext[1:], -1, 1) |
| invertedpendulum | InvertedPendulum-v5 | 4 | 1 | 2 | qpos, qvel uniform (0.01) | qpos, qvel |
| invertedpendulum-masked | InvertedPendulum-v5 | 2 | 1 | 2 | as above | (pole angle, pole ang. vel.) = obs[[1, 3]] |

The reset draws are made with the same Generator calls in the same order as the env's
`reset_model` (`uniform(low=-s, high=s, size=nq)` then `uniform(...)` or
`s * standard_normal(nv)`), so a Generator seeded like the env's `np_random` gives the same
initial state bit for bit.

This module also holds the two types every backend shares: `TaskError` (re-exported by
`lumos_bridge.tasks`) and the `Simulator` interface.
"""

from __future__ import annotations

import abc
import dataclasses
import os
from collections.abc import Callable, Sequence

import numpy as np

MAX_EPISODE_STEPS = 1000  # every source task's TimeLimit in gymnasium's registry


class TaskError(Exception):
    """A bad task name, task file or target env; the message is one line."""


def one_line(text: object) -> str:
    """Collapses an exception text onto one line."""
    return " ".join(str(text).split())


# ----------------------------------------------------------------------------------------
# Seeds
# ----------------------------------------------------------------------------------------

#: Appended to a world's seed tuple, with the episode number, to seed its auto-resets.
#: (numpy's SeedSequence ignores trailing zero words, so (s,) and (s, 0) seed the same
#: stream; the tag keeps auto-reset seeds apart from any seed tuple a caller would use.)
AUTORESET_TAG = 0x4C554D4F


def check_seeds(seeds: Sequence[Sequence[int]]) -> list[tuple[int, ...]]:
    """Validates seed tuples: each a non-empty tuple of non-negative ints."""
    out = []
    for i, s in enumerate(seeds):
        try:
            t = tuple(int(x) for x in s)
        except TypeError:
            raise ValueError(f"seeds[{i}] = {s!r} is not a tuple of ints") from None
        if not t or min(t) < 0 or any(int(x) != x for x in s):
            raise ValueError(f"seeds[{i}] = {s!r}: need a non-empty tuple of non-negative ints")
        out.append(t)
    return out


_M64 = (1 << 64) - 1


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _M64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _M64
    return x ^ (x >> 31)


def _pcg_state(seed: tuple[int, ...]) -> dict:
    """PCG64 state of a seed tuple: two chained splitmix64 hashes of its words.

    numpy's SeedSequence costs ~35 us per tuple, which was 15 % of a HalfCheetah chunk's
    time (256 rollouts); this costs ~3 us and every tuple still gets its own stream
    (a 128-bit state; the increment is odd as PCG requires).
    """
    h1, h2 = 0x6C756D6F73000001, 0x6C756D6F73000002
    for w in seed:
        h1 = _splitmix64(h1 ^ (int(w) & _M64))
        h2 = _splitmix64(h2 ^ h1)
    return {"bit_generator": "PCG64",
            "state": {"state": (h1 << 64) | h2, "inc": (_splitmix64(h1 ^ h2) << 1) | 1},
            "has_uint32": 0, "uinteger": 0}


def seed_rng(seed: tuple[int, ...]) -> np.random.Generator:
    """A fresh Generator that draws the initial state of the rollout with this seed tuple."""
    bg = np.random.PCG64()
    bg.state = _pcg_state(tuple(seed))
    return np.random.Generator(bg)


class SeedStreams:
    """The same streams as `seed_rng`, through one reused Generator (batched resets).

    `rng(seed)` re-seeds and returns the shared Generator: use it before the next call.
    """

    def __init__(self) -> None:
        self._bg = np.random.PCG64()
        self._gen = np.random.Generator(self._bg)

    def rng(self, seed: tuple[int, ...]) -> np.random.Generator:
        self._bg.state = _pcg_state(seed)
        return self._gen


def autoreset_seed(seed: tuple[int, ...], episode: int) -> tuple[int, ...]:
    """Seed of a closed-loop world's `episode`-th auto-reset (episode >= 1)."""
    return (*seed, AUTORESET_TAG, int(episode))


# ----------------------------------------------------------------------------------------
# Source specifications
# ----------------------------------------------------------------------------------------

def gym_asset(xml_file: str) -> str:
    """Absolute path of one of Gymnasium's MuJoCo XML files."""
    import gymnasium.envs.mujoco as gm

    return os.path.join(os.path.dirname(gm.__file__), "assets", xml_file)


@dataclasses.dataclass(frozen=True)
class SourceSpec:
    """One source task. All functions are vectorised over leading batch dimensions.

    observe(qpos, qvel, cfrc) -> obs; `cfrc` (..., nbody, 6) is data.cfrc_ext (Ant only,
    else None).
    outcome(track_before, track_after, qpos, qvel, cfrc, actions, dt) -> (reward, terminated);
    `track` is the position the forward reward differentiates: qpos[:track_dim] or, for Ant,
    the main body's xpos[:2] (`track_xpos_body`), read before and after the env step.
    """

    name: str
    gym_id: str
    xml_file: str
    frame_skip: int
    obs_dim: int
    act_dim: int
    noise_scale: float
    qvel_noise: str  # "uniform" | "normal"
    observe: Callable
    outcome: Callable
    description: str
    track_dim: int = 1
    track_xpos_body: int | None = None  # Ant: body 1 (torso) xpos, as Gymnasium uses
    needs_cfrc: bool = False  # observation uses data.cfrc_ext (mj_rnePostConstraint)
    observed_indices: tuple[int, ...] | None = None  # masked variants: kept obs indices

    @property
    def xml_path(self) -> str:
        return gym_asset(self.xml_file)

    def draw_initial(self, rng: np.random.Generator, init_qpos: np.ndarray,
                     init_qvel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """qpos, qvel of one reset, with the env's reset_model calls in the same order."""
        s = self.noise_scale
        qpos = init_qpos + rng.uniform(low=-s, high=s, size=init_qpos.size)
        if self.qvel_noise == "uniform":
            qvel = init_qvel + rng.uniform(low=-s, high=s, size=init_qvel.size)
        else:
            qvel = init_qvel + s * rng.standard_normal(init_qvel.size)
        return qpos, qvel


def _ctrl_cost(weight: float, actions: np.ndarray) -> np.ndarray:
    # Gymnasium: weight * np.sum(np.square(action)), in the action's own dtype
    return weight * np.sum(np.square(actions), axis=-1)


# -- observations --

def _obs_swimmer(qpos, qvel, cfrc=None):
    return np.concatenate([qpos[..., 2:], qvel], axis=-1)


def _obs_halfcheetah(qpos, qvel, cfrc=None):
    return np.concatenate([qpos[..., 1:], qvel], axis=-1)


def _obs_walker2d(qpos, qvel, cfrc=None):
    return np.concatenate([qpos[..., 1:], np.clip(qvel, -10, 10)], axis=-1)


def _obs_ant(qpos, qvel, cfrc):
    contact = np.clip(cfrc[..., 1:, :], -1.0, 1.0)
    contact = contact.reshape(*contact.shape[:-2], -1)
    return np.concatenate([qpos[..., 2:], qvel, contact], axis=-1)


def _obs_pendulum(qpos, qvel, cfrc=None):
    return np.concatenate([qpos, qvel], axis=-1)


def _obs_pendulum_masked(qpos, qvel, cfrc=None):
    return np.stack([qpos[..., 1], qvel[..., 1]], axis=-1)


# -- rewards and termination (operation order as in Gymnasium, for identical rounding) --

def _outcome_swimmer(before, after, qpos, qvel, cfrc, actions, dt):
    xy_velocity = (after - before) / dt
    forward_reward = 1.0 * xy_velocity[..., 0]
    reward = forward_reward - _ctrl_cost(1e-4, actions)
    return reward, np.zeros(reward.shape, bool)


def _outcome_halfcheetah(before, after, qpos, qvel, cfrc, actions, dt):
    x_velocity = (after[..., 0] - before[..., 0]) / dt
    forward_reward = 1.0 * x_velocity
    reward = forward_reward - _ctrl_cost(0.1, actions)
    return reward, np.zeros(reward.shape, bool)


def _walker2d_healthy(qpos):
    z, angle = qpos[..., 1], qpos[..., 2]
    return (0.8 < z) & (z < 2.0) & (-1.0 < angle) & (angle < 1.0)


def _outcome_walker2d(before, after, qpos, qvel, cfrc, actions, dt):
    x_velocity = (after[..., 0] - before[..., 0]) / dt
    forward_reward = 1.0 * x_velocity
    healthy = _walker2d_healthy(qpos)
    rewards = forward_reward + healthy * 1.0
    reward = rewards - _ctrl_cost(1e-3, actions)
    return reward, ~healthy


def _ant_healthy(qpos, qvel):
    finite = np.isfinite(qpos).all(axis=-1) & np.isfinite(qvel).all(axis=-1)
    z = qpos[..., 2]
    return finite & (0.2 <= z) & (z <= 1.0)


def _outcome_ant(before, after, qpos, qvel, cfrc, actions, dt):
    xy_velocity = (after - before) / dt
    forward_reward = xy_velocity[..., 0] * 1.0
    healthy = _ant_healthy(qpos, qvel)
    rewards = forward_reward + healthy * 1.0
    ctrl_cost = _ctrl_cost(0.5, actions)
    contact = np.square(np.clip(cfrc, -1.0, 1.0))
    contact_cost = 5e-4 * np.sum(contact.reshape(*contact.shape[:-2], -1), axis=-1)
    costs = ctrl_cost + contact_cost
    return rewards - costs, ~healthy


def _outcome_pendulum(before, after, qpos, qvel, cfrc, actions, dt):
    obs = _obs_pendulum(qpos, qvel)
    terminated = ~np.isfinite(obs).all(axis=-1) | (np.abs(obs[..., 1]) > 0.2)
    reward = (~terminated).astype(np.float64)
    return reward, terminated


SOURCES: dict[str, SourceSpec] = {
    s.name: s
    for s in [
        SourceSpec("swimmer", "Swimmer-v5", "swimmer.xml", 4, 8, 2, 0.1, "uniform",
                   _obs_swimmer, _outcome_swimmer,
                   "Swimmer-v5: 3-link swimmer in viscous fluid, obs qpos[2:] + qvel",
                   track_dim=2),
        SourceSpec("halfcheetah", "HalfCheetah-v5", "half_cheetah.xml", 5, 17, 6, 0.1,
                   "normal", _obs_halfcheetah, _outcome_halfcheetah,
                   "HalfCheetah-v5: planar cheetah, obs qpos[1:] + qvel"),
        SourceSpec("walker2d", "Walker2d-v5", "walker2d_v5.xml", 4, 17, 6, 5e-3, "uniform",
                   _obs_walker2d, _outcome_walker2d,
                   "Walker2d-v5: planar biped, obs qpos[1:] + clip(qvel, -10, 10)"),
        SourceSpec("ant", "Ant-v5", "ant.xml", 5, 105, 8, 0.1, "normal",
                   _obs_ant, _outcome_ant,
                   "Ant-v5: quadruped, obs qpos[2:] + qvel + clip(cfrc_ext[1:], -1, 1)",
                   track_dim=2, track_xpos_body=1, needs_cfrc=True),
        SourceSpec("invertedpendulum", "InvertedPendulum-v5", "inverted_pendulum.xml", 2, 4,
                   1, 0.01, "uniform", _obs_pendulum, _outcome_pendulum,
                   "InvertedPendulum-v5 (cart-pole): obs cart pos, pole angle, cart vel, "
                   "pole ang. vel."),
        SourceSpec("invertedpendulum-masked", "InvertedPendulum-v5", "inverted_pendulum.xml",
                   2, 2, 1, 0.01, "uniform", _obs_pendulum_masked, _outcome_pendulum,
                   "InvertedPendulum-v5 physics, obs only (pole angle, pole ang. vel.) = "
                   "obs[[1, 3]]; source of the pixel task",
                   observed_indices=(1, 3)),
    ]
}


def source_spec(name: str) -> SourceSpec:
    try:
        return SOURCES[name]
    except KeyError:
        raise TaskError(
            f"unknown source '{name}' (known: {', '.join(SOURCES)})") from None


# ----------------------------------------------------------------------------------------
# The simulator interface
# ----------------------------------------------------------------------------------------

class Simulator(abc.ABC):
    """What `lumos_bridge.tasks.make_simulator` returns, for any task and role.

    Attributes: task, role ("source" | "target"), obs_dim, act_dim, act_low, act_high
    (float32, (act_dim,)), frame_skip, max_episode_steps, and after each `step` final_obs:
    (n, obs_dim), the terminal observation of every world that was done in that step (rows of
    the other worlds are stale).

    open_loop(actions (>= horizon-1, act_dim), seeds [tuple per rollout], horizon)
        -> obs (horizon, n, obs_dim) float64: obs[0] is the observation of s_0, obs[t] the
        observation after actions[0..t-1]. Termination is ignored (physics continues).
    reset(seeds) -> (n, obs_dim); step(actions (n, act_dim)) -> (obs, reward, terminated,
        truncated): closed-loop batched stepping, same-step auto-reset (see `step`).
    """

    task: str
    role: str
    obs_dim: int
    act_dim: int
    act_low: np.ndarray
    act_high: np.ndarray
    frame_skip: int
    max_episode_steps: int = MAX_EPISODE_STEPS
    final_obs: np.ndarray | None = None

    @abc.abstractmethod
    def open_loop(self, actions: np.ndarray, seeds: Sequence[tuple[int, ...]],
                  horizon: int) -> np.ndarray:
        """(horizon, n, obs_dim) observations of n open-loop rollouts."""

    @abc.abstractmethod
    def reset(self, seeds: Sequence[tuple[int, ...]]) -> np.ndarray:
        """Closed loop: (n, obs_dim) first observations."""

    @abc.abstractmethod
    def step(self, actions: np.ndarray):
        """Closed loop: (obs, reward, terminated, truncated), same-step auto-reset."""

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # shared argument checks
    def _check_open_loop_args(self, actions, seeds, horizon):
        horizon = int(horizon)
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        seeds = check_seeds(seeds)
        a = np.asarray(actions, dtype=np.float64)
        if horizon > 1:
            if a.ndim != 2 or a.shape[1] != self.act_dim or a.shape[0] < horizon - 1:
                raise ValueError(
                    f"actions must have shape (>= {horizon - 1}, {self.act_dim}), "
                    f"got {a.shape}")
            a = np.ascontiguousarray(a[:horizon - 1])
        else:
            a = np.zeros((0, self.act_dim))
        return a, seeds, horizon

    def _check_step_actions(self, actions, n):
        a = np.asarray(actions)
        if a.dtype.kind != "f":
            a = a.astype(np.float64)
        if a.shape != (n, self.act_dim):
            raise ValueError(f"actions must have shape ({n}, {self.act_dim}), got {a.shape}")
        return a


def load_model(spec: SourceSpec):
    """The task's MjModel with what both backends derive from it, as MujocoEnv does:
    (model, act_low, act_high, init_qpos, init_qvel), action bounds in float32."""
    import mujoco

    model = mujoco.MjModel.from_xml_path(spec.xml_path)
    if model.nu != spec.act_dim:
        raise RuntimeError(f"{spec.xml_file}: nu={model.nu}, expected {spec.act_dim}")
    low, high = model.actuator_ctrlrange.copy().astype(np.float32).T
    fresh = mujoco.MjData(model)
    return model, low.copy(), high.copy(), fresh.qpos.ravel().copy(), fresh.qvel.ravel().copy()
