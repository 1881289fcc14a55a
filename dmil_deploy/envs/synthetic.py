"""A synthetic task family whose sub-skill structure is known by construction.

A 2-D point mass; the observation is [x, y, cx, cy] and the action a displacement (dx, dy). Three sub-skills
are shared by every task, each a constant-speed motion with a little state-dependent steering:

    0  east        (v, 0)
    1  north       (0, v)
    2  north-east  (v, v) / sqrt(2)

A task is an ordered pair of distinct skills (first, second) and a threshold d: the expert runs `first` while
that skill's progress coordinate (x, y or (x + y) / sqrt(2)) is below d, then `second`. Every skill moves
every progress coordinate forwards, so the switch happens once and depends on the state only, as DMIL's high
level assumes; where it happens and which skill comes first differ per task. A task also has a context
(cx, cy) that the observation (the 2-D position) does not include, so nothing but the demonstration tells a
policy which task it is in. Every demonstration carries its true skill labels in `info["skills"]`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dmil_deploy.data.demos import Demo

if TYPE_CHECKING:
    from dmil_deploy.algo.config import TrainConfig

SKILL_NAMES = ("east", "north", "north-east")
SPEED, LENGTH = 0.08, 30
_DIRECTIONS = np.array([[1.0, 0.0], [0.0, 1.0], [np.sqrt(0.5), np.sqrt(0.5)]])


@dataclass(frozen=True)
class PointTask:
    first: int
    second: int
    threshold: float
    context: tuple[float, float] = (0.0, 0.0)

    @property
    def name(self) -> str:
        return f"{SKILL_NAMES[self.first]}-then-{SKILL_NAMES[self.second]}@{self.threshold:+.2f}"


def skill_action(skill: int, pos: np.ndarray) -> np.ndarray:
    # Constant heading plus a small pull towards the diagonal band, so skills are (mildly) state-dependent.
    return SPEED * _DIRECTIONS[skill] + 0.02 * np.tanh(pos[::-1] - pos)


def progress(skill: int, pos: np.ndarray) -> float:
    return float(pos @ _DIRECTIONS[skill])


def expert_skill(task: PointTask, pos: np.ndarray) -> int:
    return task.first if progress(task.first, pos) < task.threshold else task.second


def rollout_expert(task: PointTask, rng: np.random.Generator, noise: float = 0.0) -> Demo:
    """One demonstration of LENGTH steps from a random start in the south-west corner.

    `noise`: std of Gaussian noise on the recorded actions (an imperfect demonstrator).
    """
    pos = rng.uniform(-1.0, -0.6, 2)
    obs, act, skills = [], [], []
    for _ in range(LENGTH):
        k = expert_skill(task, pos)
        a = skill_action(k, pos)
        obs.append(pos.copy())
        act.append(a + noise * rng.standard_normal(2) if noise else a)
        skills.append(k)
        pos = pos + a
    return Demo(np.array(obs), np.array(act), {"skills": np.array(skills), "task": task.name})


def _tasks(orders: list[tuple[int, int]], thresholds: tuple[float, ...], seed: int) -> list[PointTask]:
    rng = np.random.default_rng(seed)
    return [PointTask(f, s, d, tuple(rng.uniform(-1, 1, 2).round(3))) for f, s in orders for d in thresholds]


def train_tasks() -> list[PointTask]:
    return _tasks([(0, 1), (1, 0), (0, 2), (2, 0), (1, 2)], (-0.5, -0.3, -0.1), seed=1)


def test_tasks() -> list[PointTask]:
    """Held out: an ordering never seen in training, and thresholds and contexts never seen either."""
    return _tasks([(2, 1), (0, 1), (1, 2)], (-0.4, -0.2), seed=2)


def make_dataset(tasks: list[PointTask], demos_per_task: int, seed: int, noise: float = 0.0) -> dict[str, list[Demo]]:
    rng = np.random.default_rng(seed)
    return {t.name: [rollout_expert(t, rng, noise) for _ in range(demos_per_task)] for t in tasks}


def synthetic_config(**overrides) -> TrainConfig:
    """The training configuration this family is meant for (the `synthetic` preset)."""
    from dmil_deploy.algo.config import make_config

    return make_config("synthetic", **overrides)
