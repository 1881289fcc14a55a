"""The environment adapter that demonstration collection, evaluation and the simulated arms share."""

from __future__ import annotations

from typing import Protocol

import numpy as np


class EnvAdapter(Protocol):
    """One task of one simulator, with its scripted expert."""

    task: str
    obs_dim: int
    act_dim: int
    act_low: np.ndarray
    act_high: np.ndarray
    control_rate_hz: float
    max_steps: int

    def reset(self, seed: int) -> np.ndarray:
        """A fresh variation of the task drawn from `seed` (the same seed gives the same variation)."""
        ...

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """Apply one action; returns (next observation, success)."""
        ...

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        """The scripted expert's (clean) action for the current state."""
        ...

    def score(self) -> dict[str, float]:
        """The episode so far, measured beyond success, recorded with every evaluation episode: {} where success
        says it all; Kitchen counts the sub-tasks completed in order and in any order. A `disturbed` entry above 0
        (objects the task does not name were moved) keeps the episode out of the demonstrations."""
        ...

    def close(self) -> None: ...
