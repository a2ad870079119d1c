"""A third-party Gymnasium env for the adapter tests: written against Gymnasium only (no marl_ros
import), with a MultiDiscrete action space that has start offsets, an observation of shape
(1, 1), no action masks and no per-sub-action rewards in info, and a TimeLimit from its spec.

Importing this module registers "gym_helpers/Corridor-v0"; `gymnasium.make(
"gym_helpers:gym_helpers/Corridor-v0")` imports it by name (how `marl-ros experiment --gym-id`
reaches it, with this folder on PYTHONPATH)."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

CORRIDOR_ID = "gym_helpers/Corridor-v0"
CORRIDOR_STEPS = 60


class Corridor(gymnasium.Env):
    """Walk right along a corridor of `length` cells: sub-action 0 is the direction (-1, 0, +1),
    sub-action 1 a stride (1 or 2 cells). With probability `slip` the walker stays. +1 and the
    end of the episode at the last cell, -0.01 per step otherwise."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, length: int = 8, slip: float = 0.1) -> None:
        self.length = int(length)
        self.slip = float(slip)
        self.action_space = spaces.MultiDiscrete([3, 2], start=[-1, 1])
        self.observation_space = spaces.Box(0.0, self.length - 1.0, shape=(1, 1),
                                            dtype=np.float32)
        self._cell = 0

    def _obs(self) -> np.ndarray:
        return np.array([[self._cell]], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Back to cell 0."""
        super().reset(seed=seed)
        self._cell = 0
        return self._obs(), {}

    def step(self, action):
        """Move by direction x stride unless the walker slips."""
        direction, stride = (int(a) for a in action)
        if self.np_random.random() >= self.slip:
            self._cell = int(np.clip(self._cell + direction * stride, 0, self.length - 1))
        at_end = self._cell == self.length - 1
        return self._obs(), 1.0 if at_end else -0.01, at_end, False, {}


if CORRIDOR_ID not in gymnasium.registry:
    gymnasium.register(CORRIDOR_ID, entry_point=Corridor, max_episode_steps=CORRIDOR_STEPS)
