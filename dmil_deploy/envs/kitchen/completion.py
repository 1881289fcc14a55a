"""The env's own measures of the kitchen's objects: how far a sub-task is from complete (its goal distance), the
completion test, and the objects a task does not name (those it must not disturb).

The goal table is gymnasium-robotics' (kitchen_env.py), imported on first use, not with this module: it loads
gymnasium and MuJoCo, which picks its GL backend from MUJOCO_GL when first imported, and the adapter (which imports
this module at its top) sets that only when it builds the env.
"""

from __future__ import annotations

from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from dmil_deploy.envs.kitchen.suites import SUBTASKS

if TYPE_CHECKING:
    import mujoco

OBJECT_QPOS = slice(9, 30)  # the objects' joint readings in qpos: the observation's object_qpos slot


def _goal_table() -> ModuleType:
    """gymnasium-robotics' kitchen module: OBS_ELEMENT_INDICES, OBS_ELEMENT_GOALS, BONUS_THRESH."""
    from gymnasium_robotics.envs.franka_kitchen import kitchen_env

    return kitchen_env


def goal_distance(object_qpos: np.ndarray, name: str) -> np.ndarray:
    """The env's own completion measure of sub-task `name`, |qpos[its indices] - goal| (complete below
    BONUS_THRESH), from the objects' readings qpos[9:30]: one state's, or a [steps, 21] array of them."""
    table = _goal_table()
    indices = np.asarray(table.OBS_ELEMENT_INDICES[name]) - OBJECT_QPOS.start
    return np.linalg.norm(np.asarray(object_qpos)[..., indices] - table.OBS_ELEMENT_GOALS[name], axis=-1)


def task_distance(data: mujoco.MjData, name: str) -> float:
    """goal_distance in the simulator's present state."""
    return float(goal_distance(data.qpos[OBJECT_QPOS], name))


def is_complete(distance: np.ndarray | float) -> np.ndarray | bool:
    """The env's own test on goal distances: complete within BONUS_THRESH."""
    return distance < _goal_table().BONUS_THRESH


def bystanders(subtasks: tuple[str, ...]) -> list[np.ndarray]:
    """The qpos indices of each object the task does not name: the other sub-tasks' objects, and the knobs (with
    their burners) no sub-task reads."""
    indices_of = _goal_table().OBS_ELEMENT_INDICES
    named = {int(i) for indices in indices_of.values() for i in indices}
    others = [np.asarray(indices_of[n]) for n in SUBTASKS if n not in subtasks]
    unused = sorted(set(range(OBJECT_QPOS.start, OBJECT_QPOS.stop)) - named)
    return others + [np.array(unused[i : i + 2]) for i in range(0, len(unused), 2)]
