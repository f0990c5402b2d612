"""Any built-in task (source or target) as a one-world `gymnasium.Env`.

Used to train PPO from scratch ON A TARGET (sim_bridge/scripts/scratch_ppo.py), the
baseline LUMOS is compared against. The env steps exactly the simulator `lumos deploy`
evaluates on (`tasks.make_simulator(task, "target", ...)`: the same physics, reward,
termination, 1000-step truncation and observation transformation), so a scratch policy and
π_S∘Û are scored on the same task. The transformation is the task's definition (what the
target's sensors output), not its undo: nothing here reads a ground-truth undo.

Seeding: episode k after `reset(seed=s)` starts from the seed tuple (s, EPISODE_TAG, k), so a
seeded env is deterministic across episodes. Without a seed the first reset draws one from
`np_random`.

The simulator auto-resets a finished world in the same step; this env returns that step's
terminal observation (`final_obs`) and leaves the next start to the caller's `reset()`, as
Gymnasium expects (the simulator's own fresh start is simply overwritten).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from .tasks import make_simulator, task_info

EPISODE_TAG = 11  # seed-tuple tag of gym episodes (deploy uses 7, calibration roles 0/1)


class TaskEnv(gym.Env):
    """One world of `task` (a name from `lumos tasks`) in the role "target"."""

    metadata = {"render_modes": []}

    def __init__(self, task: str, nthreads: int = 1):
        self.task = task
        self.info = task_info(task)
        self.sim = make_simulator(task, "target", nthreads)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.sim.obs_dim,), np.float64)
        self.action_space = gym.spaces.Box(self.sim.act_low, self.sim.act_high, dtype=np.float32)
        self._base: int | None = None
        self._episode = 0

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._base, self._episode = int(seed), 0
        elif self._base is None:
            self._base, self._episode = int(self.np_random.integers(2**31)), 0
        else:
            self._episode += 1
        obs = self.sim.reset([(self._base, EPISODE_TAG, self._episode)])
        return obs[0].copy(), {}

    def step(self, action):
        a = np.asarray(action)
        if a.dtype.kind != "f":
            a = a.astype(np.float64)
        obs, reward, terminated, truncated = self.sim.step(a.reshape(1, -1))
        te, tr = bool(terminated[0]), bool(truncated[0])
        o = self.sim.final_obs[0] if (te or tr) else obs[0]
        return o.copy(), float(reward[0]), te, tr, {}

    def close(self):
        self.sim.close()
