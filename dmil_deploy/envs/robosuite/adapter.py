"""robosuite 1.5 (Panda arm, OSC_POSE): a family of manipulation tasks with scripted experts, one shared layout.

Every task is built with the BASIC composite controller (OSC_POSE arm + gripper), 20 Hz control, object
observations on, no cameras. Every reset draws the initial placement (and robot joint noise) from the episode's
seed: the env's `rng` is re-seeded in place, which is the generator robosuite's placement samplers and robot
reset share, so the same seed gives the same placement and different seeds different ones.

Actions (7-d, in [-1, 1]): [dx dy dz drx dry drz grip]. Position deltas are scaled by robosuite to 5 cm and
rotation deltas (axis-angle, world/base frame) to 0.5 rad per unit; grip +1 closes the fingers, -1 opens them.

Observation (float32, one layout for every task so one network serves the family): the embodiment's
(`panda-robosuite.json` in dmil_deploy/embodiments/builtin, version 4), every slot computed here from the simulator:

    robot0_joint_pos        the arm's 7 joint angles (rad)
    robot0_eef_pos          the grip site's position (world frame, m)
    robot0_eef_rot          the grip site's rotation matrix, row-major (a quaternion of the top-down hand sits at
                            w = 0, where its sign flips from one step to the next)
    robot0_gripper_qpos     the two finger joints (m); robot0_gripper_qvel their velocities (m/s)
    object_a_pos / _quat    object A's position and quaternion (x, y, z, w; robosuite's convention)
    object_a_to_eef_pos     the grip site's position minus object A's
    object_a_rot_in_eef     object A's rotation matrix in the grip site's frame (R_site^T R_a), row-major: the turn
                            a grasp needs, which single-task BC did not learn from the two absolute orientations
                            (version 2 had no such slot)
    object_b_*              the same for object B (object A again where a task has no object B; version 3 had
                            zeros there)
    articulation            [door hinge angle, door lever (latch) angle] in rad (zeros but in Door)
    prev_action             the action executed at the previous step, clipped to [-1, 1] (the hold action, hand
                            open, after a reset): it shows what the arm was doing, e.g. that the hand is closing

Objects A / B per task (absolute poses read from the simulator: the `*_to_robot0_eef_*` observables are zeros
in the first observation after a reset in PickPlace and NutAssembly, so they are not used):

    Lift               A = the cube                  B = none (A's values repeated)
    Stack              A = cubeA (picked up)         B = cubeB (the base)
    PickPlace<Object>  A = the object (Can, Milk,    B = the object's target quadrant of bin 2
                       Bread or Cereal)                  (fixed; centre at bin height, quat identity)
    Door               A = the lever (latch body)    B = the door panel (door body)
    NutAssembly<Shape> A = the nut (Square, Round)   B = its peg (fixed; peg1 the square's, peg2 the round's)

Version 1 of the embodiment (66-d: robosuite's proprio-state with joint velocities and accelerations, then the
object poses) is what the first Panda bundles were trained on; a bundle that names it is refused.

Success is robosuite's own `_check_success()`. The scripted experts are in experts.py (one class per task, on
control.py's shared machinery); each reads its task through this adapter as a `Scene` (scene.py).
"""

from __future__ import annotations

import logging
import os

import numpy as np

from dmil_deploy.embodiments import PANDA_ROBOSUITE
from dmil_deploy.envs.geometry import quat_xyzw_to_mat
from dmil_deploy.envs.robosuite.experts import EXPERTS

TASKS = tuple(EXPERTS)

OBS_KEYS = PANDA_ROBOSUITE.obs_keys  # the layout is the embodiment's
OBS_DIM = PANDA_ROBOSUITE.obs_dim
HOLD = np.array(PANDA_ROBOSUITE.hold_action)
# The Panda families for meta-training. Panda9 holds out two tasks made of the training tasks' sub-skills but not
# among them: Lift (reach, top-down grasp, lift: the first half of every pick) and PickPlaceCereal (pick and place
# into a bin quadrant, as three training objects do, with a new object shape and quadrant). The round nut trains:
# the square nut is the family's weakest imitation (docs/results/panda.md), so holding out its twin would measure that.
SUITES = {
    "Panda5": {"train": ["Stack", "PickPlaceCan", "Door", "NutAssemblySquare"], "test": ["Lift"]},
    "Panda9": {
        "train": [
            "Stack",
            "PickPlaceCan",
            "PickPlaceMilk",
            "PickPlaceBread",
            "Door",
            "NutAssemblySquare",
            "NutAssemblyRound",
        ],
        "test": ["Lift", "PickPlaceCereal"],
    },
}


def suite_tasks(suite: str) -> dict[str, list[str]]:
    """{"train": [...], "test": [...]} for a named family, or a comma list of tasks (all for training)."""
    if suite in SUITES:
        return {k: list(v) for k, v in SUITES[suite].items()}
    names = [n.strip() for n in suite.split(",") if n.strip()]
    unknown = [n for n in names if n not in TASKS]
    if unknown or not names:
        raise ValueError(f"unknown robosuite task(s) {unknown or suite!r}; suites: {sorted(SUITES)}, tasks: {TASKS}")
    return {"train": names, "test": []}


_MAX_STEPS = {t: 400 if t.startswith(("PickPlace", "NutAssembly")) else 300 for t in TASKS}


class _DropBelowError(logging.Filter):
    """Drops robosuite's INFO / WARNING console spam (macros file, optional robot packages, controller loads)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.ERROR


def _quiet_robosuite() -> None:
    # A filter survives the `setLevel` robosuite's logger calls on import; add it once, before the import.
    logger = logging.getLogger("robosuite_logs")
    if not any(isinstance(f, _DropBelowError) for f in logger.filters):
        logger.addFilter(_DropBelowError())


# ----------------------------------------------------------------------------------------------- adapter


class RobosuiteAdapter:
    """One robosuite Panda task, a seeded placement per episode, with its scripted expert (to which it is the
    expert's `Scene`)."""

    obs_keys = OBS_KEYS  # what `_obs` fills, in order
    obs_dim = OBS_DIM
    act_dim = 7
    control_rate_hz = 20.0

    def __init__(self, task: str) -> None:
        if task not in TASKS:
            raise ValueError(f"unknown robosuite task {task!r}; tasks: {TASKS}")
        os.environ.setdefault("MUJOCO_GL", "egl")
        _quiet_robosuite()
        import robosuite as suite
        from robosuite.controllers import load_composite_controller_config

        self.task = task
        self.max_steps = _MAX_STEPS[task]
        self.act_low = -np.ones(self.act_dim, dtype=np.float32)
        self.act_high = np.ones(self.act_dim, dtype=np.float32)
        ctrl = load_composite_controller_config(controller="BASIC", robot="Panda")
        self.env = suite.make(
            task,
            robots="Panda",
            controller_configs=ctrl,
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            use_object_obs=True,
            control_freq=int(self.control_rate_hz),
            horizon=self.max_steps + 10,  # the adapter enforces max_steps; keep robosuite's `done` out of the way
            hard_reset=False,
            ignore_done=True,
            seed=0,
        )
        self.sim = self.env.sim
        self.site_id = self.env.robots[0].eef_site_id["right"]
        self.q7_addr = self.sim.model.get_joint_qpos_addr("robot0_joint7")
        self.base_id = self._body(self.env.robots[0].robot_model.root_body)
        robot = self.env.robots[0]
        self.joint_qpos_addrs = list(robot._ref_joint_pos_indexes)
        self.finger_qpos_addrs = list(robot._ref_gripper_joint_pos_indexes["right"])
        self.finger_qvel_addrs = list(robot._ref_gripper_joint_vel_indexes["right"])
        self.prev_action = HOLD.copy()
        self._setup_task_refs()
        self.steps = 0
        self.expert = EXPERTS[task](self)

    # ------------------------------------------------------------------ task references / observation

    def _body(self, name: str) -> int:
        return self.sim.model.body_name2id(name)

    def _setup_task_refs(self) -> None:
        """Body ids of objects A / B (B may instead be a fixed target pose, or absent)."""
        env, t = self.env, self.task
        self.b_id: int | None = None
        self.b_fixed: np.ndarray | None = None
        if t == "Lift":
            self.a_id = self._body(env.cube.root_body)
        elif t == "Stack":
            self.a_id, self.b_id = self._body(env.cubeA.root_body), self._body(env.cubeB.root_body)
        elif t.startswith("PickPlace"):
            idx = env.object_id  # single_object_mode 2: the task's object
            self.a_id = env.obj_body_id[env.objects[idx].name]
            self.b_fixed = np.array(env.target_bin_placements[idx], dtype=np.float64)
        elif t == "Door":
            self.a_id, self.b_id = env.object_body_ids["latch"], env.object_body_ids["door"]
        else:  # NutAssembly*: the task's nut and its peg (peg1 the square's, peg2 the round's)
            idx = env.nut_id
            self.a_id, self.b_id = env.obj_body_id[env.nuts[idx].name], self._body(f"peg{idx + 1}")

    def pose(self, body_id: int) -> tuple[np.ndarray, np.ndarray]:
        pos = np.array(self.sim.data.body_xpos[body_id])
        w, x, y, z = self.sim.data.body_xquat[body_id]
        return pos, np.array([x, y, z, w])

    def _pose_b(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Object B's pose: a body's, a fixed target's (quaternion identity), or None where the task has none."""
        if self.b_id is not None:
            return self.pose(self.b_id)
        if self.b_fixed is not None:
            return self.b_fixed, np.array([0.0, 0.0, 0.0, 1.0])
        return None

    def slot_values(self) -> dict[str, np.ndarray]:
        """Every observation slot, by key, from the simulator's current state."""
        data = self.sim.data
        eef = np.array(data.site_xpos[self.site_id])
        values = {
            "robot0_joint_pos": data.qpos[self.joint_qpos_addrs],
            "robot0_eef_pos": eef,
            "robot0_eef_rot": np.array(data.site_xmat[self.site_id]),
            "robot0_gripper_qpos": data.qpos[self.finger_qpos_addrs],
            "robot0_gripper_qvel": data.qvel[self.finger_qvel_addrs],
            "articulation": np.zeros(2),
            "prev_action": self.prev_action,
        }
        site_rot = values["robot0_eef_rot"].reshape(3, 3)
        pose_a = self.pose(self.a_id)
        # A task without an object B repeats object A there: zeros would put B's height far outside the range
        # every training task with a B shows (a post-hoc probe on Lift: docs/results/panda.md).
        for slot, (pos, quat) in (("a", pose_a), ("b", self._pose_b() or pose_a)):
            values[f"object_{slot}_pos"], values[f"object_{slot}_quat"] = pos, quat
            values[f"object_{slot}_to_eef_pos"] = eef - pos
            values[f"object_{slot}_rot_in_eef"] = site_rot.T @ quat_xyzw_to_mat(quat)
        if self.task == "Door":
            values["articulation"] = np.array(
                [data.qpos[self.env.hinge_qpos_addr], data.qpos[self.env.handle_qpos_addr]]
            )
        return values

    def _obs(self) -> np.ndarray:
        values = self.slot_values()
        parts = [np.asarray(values[key], np.float64).reshape(dim) for key, dim in self.obs_keys]
        return np.concatenate(parts).astype(np.float32)

    # ------------------------------------------------------------------ EnvAdapter

    def reset(self, seed: int) -> np.ndarray:
        # The placement samplers and the robot's init noise hold a reference to `env.rng`: re-seed it in place.
        self.env.rng.bit_generator.state = np.random.default_rng(int(seed)).bit_generator.state
        self.env.reset()
        self.steps, self.prev_action = 0, HOLD.copy()
        self.expert.reset()
        return self._obs()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        if self.steps >= self.max_steps:
            raise RuntimeError(f"{self.task}: episode is over ({self.max_steps} steps); reset first")
        act = np.clip(np.asarray(action, dtype=np.float64).reshape(self.act_dim), -1.0, 1.0)
        self.env.step(act)
        self.steps, self.prev_action = self.steps + 1, act
        return self._obs(), bool(self.env._check_success())

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        del obs  # the scripted expert reads the simulator
        return self.expert.action()

    def score(self) -> dict[str, float]:
        return {}  # success is the whole measure of these tasks

    def close(self) -> None:
        self.env.close()
