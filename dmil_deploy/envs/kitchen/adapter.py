"""FrankaKitchen-v1 (gymnasium-robotics 1.4): long-horizon episodes of four sub-tasks in a given order.

A task is a comma list of sub-task names in order, e.g. "microwave,kettle,top-burner,light-switch" (the env's
spaces are accepted too: "top burner"; suites.py holds the names and the suites). The sub-tasks are the env's seven:

    microwave, kettle, bottom burner, top burner, light switch, slide cabinet, hinge cabinet

Observation (float32, 59-d): gymnasium-robotics' `observation`, nothing added (no goal, no task id):

    [0:9]    robot joint positions: the 7 arm joints (rad), the 2 finger joints (m)
    [9:18]   robot joint velocities
    [18:39]  object positions (21): knobs / burners (8), light switch and light (2), slide cabinet (1), hinge
             cabinet doors (2), microwave door (1), kettle pose (3 position + 4 quaternion)
    [39:59]  object velocities (20; the kettle's 6)

The env adds its own small uniform noise to the robot (1 % of 0.1 rad) and object readings.

Action (9-d, in [-1, 1]): joint velocities, 7 arm joints and the 2 fingers. The env scales them by 2 (rad/s, m/s),
clips, and drives position actuators to `observed position + velocity * dt` (dt = 0.08 s, 12.5 Hz); +1 on the two
finger dims opens the hand, -1 closes it.

Reset: the env's fixed start state, then the arm's seven joints moved by a seeded N(0, 0.01 rad) (the env itself
adds no reset noise), and the expert's jitter (waypoint offsets, speed) drawn from the same seed.

Success: all sub-tasks completed IN ORDER. A sub-task completes the first step its object is within the env's
BONUS_THRESH (0.3) of its goal (the env's own test); `completed_in_order` counts the leading sub-tasks whose first
completions come in the task's order (one completed before a predecessor never counts in order, nor do those after
it), `completed_any_order` counts every completed one. Completion latches: the tracking is ours, not the env's
(which is made with `remove_task_when_completed=False` and never terminates early).

Score (`score()`, recorded with every evaluation episode): completed_in_order, completed_any_order, and disturbed:
how many of the objects the task does not name (the other sub-tasks' objects, and the two knobs no sub-task uses)
moved more than DISTURB_TOL (rad or m, any of their joint readings) from the reset state. A demonstration must not
disturb (rollout.Episode.demonstrates).
"""

from __future__ import annotations

import os

import numpy as np

from dmil_deploy.embodiments import FRANKA_KITCHEN
from dmil_deploy.envs.kitchen.completion import bystanders, goal_distance, is_complete, task_distance
from dmil_deploy.envs.kitchen.suites import SUBTASKS, parse_task, suite_tasks, task_name

__all__ = ["SUBTASKS", "KitchenAdapter", "parse_task", "stages", "suite_tasks"]

MAX_STEPS = 280  # the env's default episode length (D4RL's kitchen)
JOINT_NOISE = 0.01  # rad, std of the seeded start-state noise on the seven arm joints
DISTURB_TOL = 0.05  # rad or m: an object the task does not name counts as disturbed past this


def stages(task: str, observations: np.ndarray) -> list[tuple[int, str]]:
    """(step, sub-task) of each sub-task's first completion along recorded observations, in step order: the first
    step its object's readings (the observation's object_qpos slot) are within BONUS_THRESH of its goal."""
    object_qpos = np.asarray(observations)[:, FRANKA_KITCHEN.slices["object_qpos"]]
    marks = []
    for name in parse_task(task):
        done = np.flatnonzero(is_complete(goal_distance(object_qpos, name)))
        if done.size:
            marks.append((int(done[0]), name))
    return sorted(marks)


class KitchenAdapter:
    """One ordered sequence of kitchen sub-tasks, a seeded start per episode, with its scripted expert.

    gymnasium-robotics, MuJoCo and the modules that import them (the arm's controller, the experts) are imported
    when an adapter is built, not with this module (as completion.py loads the env's goal table on first use):
    MuJoCo picks its GL backend from MUJOCO_GL when first imported, which is set here first, and naming the tasks
    needs none of them."""

    obs_dim = FRANKA_KITCHEN.obs_dim
    act_dim = len(FRANKA_KITCHEN.act_names)

    def __init__(self, task: str) -> None:
        self.subtasks = parse_task(task)
        self.task = task_name(self.subtasks)
        os.environ.setdefault("MUJOCO_GL", "egl")
        import gymnasium as gym
        import gymnasium_robotics

        from dmil_deploy.envs.kitchen.control import ArmController

        gym.register_envs(gymnasium_robotics)
        self.max_steps = MAX_STEPS
        self.env = gym.make(
            "FrankaKitchen-v1",
            tasks_to_complete=list(self.subtasks),
            terminate_on_tasks_completed=False,
            remove_task_when_completed=False,
            max_episode_steps=self.max_steps,
            disable_env_checker=True,
        )
        self.kitchen = self.env.unwrapped
        self.act_low = self.env.action_space.low.astype(np.float32)
        self.act_high = self.env.action_space.high.astype(np.float32)
        self.control_rate_hz = 1.0 / float(self.kitchen.robot_env.dt)
        self.arm = ArmController(self.kitchen)
        self.expert = None
        self.steps = 0
        self.first_completion: dict[str, int | None] = {}
        self.bystanders = bystanders(self.subtasks)
        self.start_qpos = self.kitchen.data.qpos.copy()

    # ------------------------------------------------------------------ episode

    def reset(self, seed: int) -> np.ndarray:
        from dmil_deploy.envs.kitchen.experts import SequenceExpert
        from dmil_deploy.envs.kitchen.subtask import Jitter

        self.env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        obs = self._perturb_arm(rng.normal(0.0, JOINT_NOISE, 7))
        self.expert = SequenceExpert(self.arm, self.subtasks, Jitter.draw(rng, self.subtasks))
        self.steps = 0
        self.first_completion = dict.fromkeys(self.subtasks)
        self.start_qpos = self.kitchen.data.qpos.copy()
        return obs

    def _perturb_arm(self, noise: np.ndarray) -> np.ndarray:
        """Move the arm's joints by `noise` (within the env's position bounds) and observe the new state."""
        import mujoco

        robot, data = self.kitchen.robot_env, self.kitchen.data
        qadr = self.arm.qadr
        data.qpos[qadr] = np.clip(data.qpos[qadr] + noise, robot.robot_pos_bound[:7, 0], robot.robot_pos_bound[:7, 1])
        mujoco.mj_forward(self.kitchen.model, data)
        # the env's own observation path, which also sets the anchor its next action is added to
        return self._observe(self.kitchen._get_obs(robot._get_obs()))

    @staticmethod
    def _observe(raw: dict) -> np.ndarray:
        return np.asarray(raw["observation"], dtype=np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        action = np.clip(np.asarray(action, dtype=np.float64), self.act_low, self.act_high)
        raw, *_ = self.env.step(action)
        self._track_completions()
        self.steps += 1
        return self._observe(raw), self.completed_in_order == len(self.subtasks)

    def _track_completions(self) -> None:
        for name in self.subtasks:
            if self.first_completion[name] is None and is_complete(task_distance(self.kitchen.data, name)):
                self.first_completion[name] = self.steps

    @property
    def completed_any_order(self) -> int:
        return sum(step is not None for step in self.first_completion.values())

    @property
    def completed_in_order(self) -> int:
        """The leading sub-tasks whose first completions are in order (a tie, the same step, counts as in order)."""
        count, last = 0, -1
        for name in self.subtasks:
            step = self.first_completion.get(name)
            if step is None or step < last:
                break
            count, last = count + 1, step
        return count

    @property
    def disturbed_objects(self) -> list[list[int]]:
        """The qpos indices of each object the task does not name that moved past DISTURB_TOL."""
        moved = np.abs(self.kitchen.data.qpos - self.start_qpos)
        return [indices.tolist() for indices in self.bystanders if np.max(moved[indices]) > DISTURB_TOL]

    @property
    def disturbed(self) -> int:
        return len(self.disturbed_objects)

    def score(self) -> dict[str, float]:
        return {
            "completed_in_order": float(self.completed_in_order),
            "completed_any_order": float(self.completed_any_order),
            "disturbed": float(self.disturbed),
        }

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        if self.expert is None:
            raise RuntimeError("reset the adapter before asking for the expert's action")
        return self.expert.act(np.asarray(obs, dtype=np.float64))

    def close(self) -> None:
        self.env.close()
