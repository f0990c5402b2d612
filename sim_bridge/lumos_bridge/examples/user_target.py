"""An example of a user's own target env: HalfCheetah-v5 seen through an "unknown" linear
map (a fixed permutation with sign flips of the 17 source coordinates).

Use it as `--target-env lumos_bridge.examples.user_target:make_env --source halfcheetah`.
The map is phi_T[k] = SIGN[k] * phi_S[PERM[k]], so the true undo is
phi_S[PERM[k]] = SIGN[k] * phi_T[k] (tests use it to check a fitted map; nothing in lumos
reads it).
"""

from __future__ import annotations

import gymnasium
import numpy as np

PERM = [3, 4, 5, 12, 13, 6, 9, 16, 8, 14, 7, 1, 0, 15, 10, 2, 11]
SIGN = [-1.0, 1.0, 1.0, -1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0, 1.0, -1.0, 1.0, 1.0, -1.0,
        -1.0, -1.0]


class PermutedSignedObservation(gymnasium.ObservationWrapper):
    """obs_T = SIGN * obs_S[PERM]."""

    def __init__(self, env: gymnasium.Env):
        super().__init__(env)
        self._perm = np.asarray(PERM)
        self._sign = np.asarray(SIGN)
        self.observation_space = gymnasium.spaces.Box(
            -np.inf, np.inf, shape=(len(PERM),), dtype=np.float64)

    def observation(self, observation):
        return self._sign * np.asarray(observation, dtype=np.float64)[self._perm]


def make_env() -> gymnasium.Env:
    return PermutedSignedObservation(gymnasium.make("HalfCheetah-v5"))


def true_undo() -> tuple[np.ndarray, np.ndarray]:
    """(A, b) with phi_S = A phi_T + b (for tests)."""
    a = np.zeros((len(PERM), len(PERM)))
    for k, (p, s) in enumerate(zip(PERM, SIGN)):
        a[p, k] = s
    return a, np.zeros(len(PERM))
