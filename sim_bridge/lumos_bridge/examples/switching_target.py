"""A test target whose transformation changes mid-deployment: Swimmer-v5 seen in a frame
rotated by 45 degrees (exactly the built-in rotated-swimmer, so its maps apply), until
each env instance has finished `LUMOS_SWITCH_AFTER` episodes (default 2); from then on
the frame is rotated by `LUMOS_SWITCH_DEG` degrees (default 135) instead.

`--target-env lumos_bridge.examples.switching_target:make_env --source swimmer` is the
drifting target; `...:make_stationary` never switches (for false-alarm runs). The drift
tests and docs/DEPLOY.md use them; nothing in lumos reads this module's internals.
"""

from __future__ import annotations

import math
import os

import gymnasium
import numpy as np

BASE_DEG = 45.0


class SwitchingRotation(gymnasium.ObservationWrapper):
    """obs[0] + angle, (obs[3], obs[4]) rotated by angle; angle switches after N episodes."""

    def __init__(self, env: gymnasium.Env, switch_after: int | None, new_deg: float):
        super().__init__(env)
        self.switch_after = switch_after
        self.new_deg = new_deg
        self.episode = 0
        self._stepped = False
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(8,), dtype=np.float64)

    def angle_deg(self) -> float:
        if self.switch_after is not None and self.episode >= self.switch_after:
            return self.new_deg
        return BASE_DEG

    def reset(self, **kwargs):
        # Only a reset after steps ends an episode: a validating reset without steps
        # does not move the switch.
        if self._stepped:
            self.episode += 1
            self._stepped = False
        return super().reset(**kwargs)

    def step(self, action):
        self._stepped = True
        return super().step(action)

    def observation(self, observation):
        x = np.asarray(observation, dtype=np.float64).copy()
        a = math.radians(self.angle_deg())
        c, s = math.cos(a), math.sin(a)
        vx, vy = x[3], x[4]
        x[3], x[4] = c * vx - s * vy, s * vx + c * vy
        x[0] += a
        return x


def make_env() -> gymnasium.Env:
    return SwitchingRotation(gymnasium.make("Swimmer-v5"),
                             int(os.environ.get("LUMOS_SWITCH_AFTER", "2")),
                             float(os.environ.get("LUMOS_SWITCH_DEG", "135")))


def make_stationary() -> gymnasium.Env:
    return SwitchingRotation(gymnasium.make("Swimmer-v5"), None, BASE_DEG)
