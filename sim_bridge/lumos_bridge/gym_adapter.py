"""A user's own target: any Gymnasium env whose observation is an unknown transformation of
a registered source task, given as an import path "package.module:make_env".

`make_env` is called with no arguments and must return a `gymnasium.Env` whose action space
is the source's (a Box of the same shape and bounds) and whose observation space is a 1-D
Box. The adapter keeps a list of such envs, one per rollout slot, created on first use and
reused, and steps them one after the other in Python (fine for user envs; `nthreads` is
not used).

Seeding: rollout i is reset with `env.reset(seed=env_seed(seeds[i]))`, an int derived from
the seed tuple by numpy's SeedSequence (`env_seed`), so the same tuple always gives the
same episode.

open_loop ignores termination like the built-in backends: after `terminated`/`truncated`
the env keeps being stepped (Gymnasium's MuJoCo envs allow it); if a step after the end
raises, the env's last observation is held for the remaining steps. An exception BEFORE any
termination is the env's own failure and is raised as a TaskError.

Closed loop (`reset`/`step`) auto-resets done envs in the same step, like `CpuSimulator`:
the returned row is the new episode's first observation, `final_obs` holds the terminal
one, the k-th reset of world i uses `env_seed(autoreset_seed(seeds[i], k))`. Truncation at
`max_episode_steps` (1000) is applied here too, in addition to the env's own TimeLimit.
Actions are passed to the env as float64 arrays (what the built-in backends simulate).
"""

from __future__ import annotations

import importlib

import numpy as np

from .sources import (MAX_EPISODE_STEPS, Simulator, SourceSpec, TaskError, autoreset_seed,
                      check_seeds, one_line)


def env_seed(seed: tuple[int, ...]) -> int:
    """The int passed to env.reset(seed=...) for a seed tuple."""
    return int(np.random.SeedSequence(list(seed)).generate_state(1, np.uint64)[0] >> np.uint64(1))


def load_env_factory(target_env: str):
    """Resolves "package.module:callable"; TaskError with a one-line message otherwise."""
    if not isinstance(target_env, str) or target_env.count(":") != 1:
        raise TaskError(f"malformed target_env {target_env!r}: expected 'package.module:make_env'")
    mod_name, attr = target_env.split(":")
    if not mod_name or not attr or not all(p.isidentifier() for p in mod_name.split(".")) \
            or not all(p.isidentifier() for p in attr.split(".")):
        raise TaskError(f"malformed target_env {target_env!r}: expected 'package.module:make_env'")
    try:
        module = importlib.import_module(mod_name)
    except ModuleNotFoundError as e:
        raise TaskError(f"target_env '{target_env}': cannot import module '{mod_name}' "
                        f"({one_line(e)})") from None
    except Exception as e:  # noqa: BLE001 - any import-time failure of user code
        raise TaskError(f"target_env '{target_env}': importing module '{mod_name}' raised "
                        f"{type(e).__name__}: {one_line(e)}") from None
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise TaskError(f"target_env '{target_env}': module '{mod_name}' has no attribute "
                            f"'{attr}'")
        obj = getattr(obj, part)
    if not callable(obj):
        raise TaskError(f"target_env '{target_env}': '{attr}' is not callable")
    return obj


def _space_text(space) -> str:
    return one_line(repr(space))


class GymTargetSimulator(Simulator):
    """The role "target" of a user env (see the module docstring)."""

    def __init__(self, target_env: str, source: SourceSpec, *, task: str | None = None,
                 nthreads: int = 1, max_episode_steps: int = MAX_EPISODE_STEPS):
        import gymnasium

        self._gymnasium = gymnasium
        self.target_env = target_env
        self.spec = source
        self.source = source.name
        self.task = task or f"user:{target_env}"
        self.role = "target"
        self.nthreads = int(nthreads)
        self.frame_skip = source.frame_skip
        self.max_episode_steps = int(max_episode_steps)
        import mujoco

        m = mujoco.MjModel.from_xml_path(source.xml_path)  # the source's action bounds
        low, high = m.actuator_ctrlrange.copy().astype(np.float32).T
        self.act_low, self.act_high = low.copy(), high.copy()
        self.act_dim = source.act_dim
        self._factory = load_env_factory(target_env)
        self._envs: list = []
        first = self._new_env()  # validates the factory now, not at the first job
        self._envs.append(first)
        space = first.observation_space
        if not isinstance(space, gymnasium.spaces.Box) or len(space.shape) != 1:
            first.close()
            raise TaskError(f"target_env '{target_env}': observation space {_space_text(space)} "
                            f"is not a 1-D Box")
        self.obs_dim = int(space.shape[0])
        self._seeds: list[tuple[int, ...]] | None = None
        self._episode = np.zeros(0, np.int64)
        self._elapsed = np.zeros(0, np.int64)
        self.final_obs = None

    def _new_env(self):
        gymnasium = self._gymnasium
        try:
            env = self._factory()
        except Exception as e:  # noqa: BLE001 - user code
            raise TaskError(f"target_env '{self.target_env}': calling it raised "
                            f"{type(e).__name__}: {one_line(e)}") from None
        if not isinstance(env, gymnasium.Env):
            raise TaskError(f"target_env '{self.target_env}' returned {type(env).__name__}, "
                            f"not a gymnasium.Env")
        space = env.action_space
        want = (self.spec.act_dim,)
        ok = isinstance(space, gymnasium.spaces.Box) and space.shape == want
        if ok:
            ok = self._bounds_match(space)
        if not ok:
            env.close()
            raise TaskError(f"target_env '{self.target_env}': action space {_space_text(space)} "
                            f"does not match source '{self.spec.name}' (Box of shape {want} "
                            f"and the source's bounds)")
        return env

    def _bounds_match(self, space) -> bool:
        return bool(np.allclose(np.asarray(space.low, np.float32), self.act_low)
                    and np.allclose(np.asarray(space.high, np.float32), self.act_high))

    def _env(self, i: int):
        while len(self._envs) <= i:
            self._envs.append(self._new_env())
        return self._envs[i]

    def _obs(self, o) -> np.ndarray:
        o = np.asarray(o, dtype=np.float64).reshape(-1)
        if o.shape != (self.obs_dim,):
            raise TaskError(f"target_env '{self.target_env}': observation of shape {o.shape}, "
                            f"expected ({self.obs_dim},)")
        return o

    def _reset_env(self, i: int, seed: tuple[int, ...]) -> np.ndarray:
        try:
            o, _ = self._env(i).reset(seed=env_seed(seed))
        except TaskError:
            raise
        except Exception as e:  # noqa: BLE001
            raise TaskError(f"target_env '{self.target_env}': reset raised "
                            f"{type(e).__name__}: {one_line(e)}") from None
        return self._obs(o)

    def _step_env(self, i: int, a: np.ndarray):
        try:
            o, r, te, tr, _ = self._env(i).step(a)
        except Exception as e:  # noqa: BLE001
            raise TaskError(f"target_env '{self.target_env}': step raised "
                            f"{type(e).__name__}: {one_line(e)}") from None
        return self._obs(o), float(r), bool(te), bool(tr)

    def open_loop(self, actions, seeds, horizon):
        a, seeds, horizon = self._check_open_loop_args(actions, seeds, horizon)
        out = np.empty((horizon, len(seeds), self.obs_dim))
        for i, s in enumerate(seeds):
            out[0, i] = self._reset_env(i, s)
            ended = False
            for t in range(horizon - 1):
                if ended:
                    try:
                        o, _, _, _ = self._step_env(i, a[t])
                    except TaskError:  # the env refuses to go on after its end: hold
                        out[t + 1:, i] = out[t, i]
                        break
                else:
                    o, _, te, tr = self._step_env(i, a[t])
                    ended = te or tr
                out[t + 1, i] = o
        return out

    def reset(self, seeds):
        seeds = check_seeds(seeds)
        obs = np.empty((len(seeds), self.obs_dim))
        for i, s in enumerate(seeds):
            obs[i] = self._reset_env(i, s)
        self._seeds = seeds
        self._episode = np.zeros(len(seeds), np.int64)
        self._elapsed = np.zeros(len(seeds), np.int64)
        self.final_obs = None
        return obs

    def step(self, actions):
        if self._seeds is None:
            raise RuntimeError("step() before reset()")
        n = len(self._seeds)
        a = np.asarray(self._check_step_actions(actions, n), dtype=np.float64)
        obs = np.empty((n, self.obs_dim))
        reward = np.empty(n)
        terminated = np.zeros(n, bool)
        truncated = np.zeros(n, bool)
        for i in range(n):
            obs[i], reward[i], terminated[i], truncated[i] = self._step_env(i, a[i])
        self._elapsed += 1
        truncated |= self._elapsed >= self.max_episode_steps
        self.final_obs = obs.copy()
        for i in np.flatnonzero(terminated | truncated):
            self._episode[i] += 1
            self._elapsed[i] = 0
            obs[i] = self._reset_env(int(i), autoreset_seed(self._seeds[i], int(self._episode[i])))
        return obs, reward, terminated, truncated

    def close(self):
        for env in self._envs:
            try:
                env.close()
            except Exception:  # noqa: BLE001
                pass
        self._envs = []
