"""A faulty user target for tests: HalfCheetah-v5 whose sensor returns NaN from step 5 on
in every episode whose reset seed is a multiple of 16 (a broken-sensor stand-in).

`--target-env lumos_bridge.examples.nan_target:make_env --source halfcheetah`
"""

from __future__ import annotations

import gymnasium
import numpy as np


class NanSensor(gymnasium.Wrapper):
    def __init__(self, env: gymnasium.Env):
        super().__init__(env)
        self._broken = False
        self._t = 0

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._broken = seed is not None and seed % 16 == 0
        self._t = 0
        return obs, info

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self._t += 1
        if self._broken and self._t >= 5:
            obs = np.full_like(obs, np.nan)
        return obs, r, term, trunc, info


def make_env() -> gymnasium.Env:
    return NanSensor(gymnasium.make("HalfCheetah-v5"))
