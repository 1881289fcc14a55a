"""The shared machinery of the Panda experts (`PandaExpert`): the phase state machine, P control of the grip site,
and the top-down pick. The per-task experts are in experts.py.

Each expert reads the simulator through its `Scene` (scene.py, which the adapter provides: object poses, the grip
site) and keeps a phase state machine, cleared by `reset()` (the adapter calls it on every episode reset). Every
phase ends on a condition the observation shows (a position reached, the fingers settled), not on a count of steps
the observation cannot show: closing ends when both fingers have stopped (closed on the object), opening when they
have stopped open. A step count remains only as a fallback bound on each phase. They P-control the grip site
position, `clip(10 * (target - eef))`, and its orientation by the axis-angle error `log(R_target R_site^T)`; the
fingers close along the x-axis of the grip site (`robot0_eef_quat_site`) and its z-axis is the approach direction.
There is no integral term: its accumulated error is a state the observation cannot show, and without it single-task
BC imitated Stack better (0.65 against 0.40 of 20 episodes, docs/results/panda.md) while every expert still solved seeds
0-49.
"""

from __future__ import annotations

import numpy as np

from dmil_deploy.envs.geometry import log_rot, wrap, yaw_of
from dmil_deploy.envs.robosuite.scene import Scene

POS_GAIN = 10.0
ROT_GAIN = 2.0
OPEN, CLOSE = -1.0, 1.0
SETTLED = 0.01  # rad/s: both finger joints slower than this have stopped (closed on the object, or fully open)
GRIP_MIN, GRIP_MAX = 3, 25  # steps a closing or opening phase lasts at least (to start moving) and at most


class PandaExpert:
    """The shared machinery: phases, P control of the grip site, and the top-down pick."""

    def __init__(self, scene: Scene) -> None:
        self.scene, self.env, self.sim = scene, scene.env, scene.sim
        self.reset()

    def reset(self) -> None:
        self.goto(0)
        self.r: np.ndarray | None = None  # the grasp rotation, chosen once per episode
        self.hold: np.ndarray | None = None  # the grip site where the hand closed (or opened)

    def action(self) -> np.ndarray:
        act = self.policy()
        self.phase_t += 1
        return np.clip(act, -1.0, 1.0).astype(np.float32)

    def policy(self) -> np.ndarray:
        raise NotImplementedError

    def goto(self, phase: int) -> None:
        self.phase, self.phase_t = phase, 0

    def fingers_settled(self) -> bool:
        """The fingers have stopped moving since this phase began commanding them (the observation's finger
        velocities show it), or the phase has lasted GRIP_MAX steps."""
        qvel = self.sim.data.qvel[self.scene.finger_qvel_addrs]
        return (self.phase_t >= GRIP_MIN and float(np.abs(qvel).max()) < SETTLED) or self.phase_t >= GRIP_MAX

    def eef(self) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.scene.site_id])

    def eef_rot(self) -> np.ndarray:
        return np.array(self.sim.data.site_xmat[self.scene.site_id]).reshape(3, 3)

    def rot_err(self, r_target: np.ndarray) -> float:
        return float(np.linalg.norm(log_rot(r_target @ self.eef_rot().T)))

    def act(
        self, target: np.ndarray, r_target: np.ndarray | None, grip: float, rot_max: float = 1.0, pos_max: float = 1.0
    ) -> np.ndarray:
        """P control of the grip site to `target` / `r_target`."""
        a = np.zeros(7)
        a[:3] = np.clip(POS_GAIN * (target - self.eef()), -pos_max, pos_max)
        if r_target is not None:
            a[3:6] = np.clip(ROT_GAIN * log_rot(r_target @ self.eef_rot().T), -rot_max, rot_max)
        a[6] = grip
        return a

    def nearer_twin(self, yaw: float) -> float:
        """The fingers are symmetric: of `yaw` and `yaw + pi`, the one nearer the hand's current closing yaw."""
        cur = yaw_of(self.eef_rot())
        return cur + wrap(yaw - cur, np.pi)

    def grasp_yaw(self, obj_rot: np.ndarray, axis: int, period: float) -> float:
        """Closing yaw along the object's `axis` (mod `period`) nearest the gripper's current closing yaw (mod pi)."""
        cur = yaw_of(self.eef_rot())
        d = wrap(yaw_of(obj_rot, axis) - cur, period)
        d = wrap(d, np.pi)
        return cur + d

    def pick(self, obj_pos: np.ndarray, r_grasp: np.ndarray, z_grasp: float, above: float = 0.08) -> np.ndarray | None:
        """Phases 0-2 of a top-down pick: hover, descend, close. Returns an action, or None once grasped."""
        eef = self.eef()
        if self.phase == 0:  # above the object, open, aligned
            target = np.array([obj_pos[0], obj_pos[1], z_grasp + above])
            if (
                np.linalg.norm((target - eef)[:2]) < 0.01
                and abs(target[2] - eef[2]) < 0.02
                and self.rot_err(r_grasp) < 0.08
            ) or self.phase_t > 60:
                self.goto(1)
            else:
                return self.act(target, r_grasp, OPEN)
        if self.phase == 1:  # straight down
            target = np.array([obj_pos[0], obj_pos[1], z_grasp])
            if np.linalg.norm(target - eef) < 0.008 or self.phase_t > 40:
                self.goto(2)
                self.hold = eef.copy()
            else:
                return self.act(target, r_grasp, OPEN)
        if self.phase == 2:  # close in place
            if self.fingers_settled():
                self.goto(3)
                return None
            return self.act(self.hold, r_grasp, CLOSE)
        return None
