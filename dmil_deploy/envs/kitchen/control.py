"""The Franka arm of FrankaKitchen-v1 as the kitchen experts drive it: `ArmController`, damped-least-squares IK on
the `end_effector` site (a 6-d pose task, with a null-space pull to the sub-task's posture, joint-limit clamping, and
gravity feed-forward), and `Command`, one step's wish.

The action maps to the simulator as the env does it (franka_env.py): a in [-1, 1] -> velocity v = 2a rad/s (m/s for
the fingers) -> position-actuator target ctrl = q_observed + v * dt (dt = 0.08 s). The actuators are stiff P
controllers (kp 870 / 120) on heavily damped joints (100 / 10 N m s/rad), so a joint moves only part of the target
offset in one step (1 - exp(-dt kp / damping)) and sags by gravity / kp: the controller scales its wanted joint step
by the inverse of that share and adds `qfrc_bias / kp`, reading kp, damping and the bias from the model.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dmil_deploy.envs.geometry import rot_vec

ARM_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2")
EE_SITE = "end_effector"
OPEN, CLOSE = 1.0, -1.0  # finger actions


def clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v if n <= limit else v * (limit / n)


@dataclass
class Command:
    """One step's wish: the site's pose, the finger action, and how much the orientation counts."""

    pos: np.ndarray
    rot: np.ndarray
    grip: float
    rot_weight: float = 1.0
    speed: float = 1.0  # scales the Cartesian speed limits
    joints: np.ndarray | None = None  # instead of the pose: move the arm's joints straight to these (rad)


class ArmController:
    """DLS IK on the end_effector site, mapped to the env's joint-velocity action (see the module docstring)."""

    V_MAX = 0.035  # m per step at speed 1
    W_MAX = 0.16  # rad per step
    GAIN = 0.6  # share of the pose error corrected per step
    DAMPING = 0.03  # DLS damping (m / rad)
    POSTURE_GAIN = 0.15
    LIMIT_MARGIN = 0.03  # rad kept from every joint limit
    JOINT_GAIN = 0.8  # share of the joint-space error closed per step
    IK_ITERATIONS = 100
    CTRL_MAX = 0.16  # rad of actuator target offset per step: the action's bound (the torque saturates from 0.1)

    def __init__(self, kitchen_env) -> None:
        robot = kitchen_env.robot_env
        self.model, self.data = kitchen_env.model, kitchen_env.data
        m = self.model
        self.dt = float(robot.dt)
        self.act_mid, self.act_rng = np.asarray(robot.act_mid, float), np.asarray(robot.act_rng, float)
        self.site = m.site(EE_SITE).id
        joints = np.array([m.joint(n).id for n in ARM_JOINTS])
        self.qadr, self.dof = m.jnt_qposadr[joints], m.jnt_dofadr[joints]
        self.finger_qadr = m.jnt_qposadr[[m.joint(n).id for n in FINGER_JOINTS]]
        self.finger_dof = m.jnt_dofadr[[m.joint(n).id for n in FINGER_JOINTS]]
        actuator_of = {int(m.actuator_trnid[a, 0]): a for a in range(m.nu)}
        actuators = [actuator_of[int(j)] for j in joints]
        self.kp = m.actuator_gainprm[actuators, 0].copy()
        tau = m.dof_damping[self.dof] / self.kp  # the joint's first-order time constant under its P actuator
        self.step_gain = 1.0 / (1.0 - np.exp(-self.dt / tau))  # target offset per radian moved in one step
        lo = np.maximum(m.jnt_range[joints, 0], robot.robot_pos_bound[:7, 0])
        hi = np.minimum(m.jnt_range[joints, 1], robot.robot_pos_bound[:7, 1])
        self.lo, self.hi = lo + self.LIMIT_MARGIN, hi - self.LIMIT_MARGIN
        self.home = np.clip(np.asarray(robot.init_qpos[:7], float), self.lo, self.hi)
        self.posture = self.home.copy()
        self._jacp, self._jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        self._scratch = mujoco.MjData(m)  # kinematics only, for IK solves

    # -- state

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[self.qadr].copy()

    @property
    def fingers(self) -> np.ndarray:
        return self.data.qpos[self.finger_qadr].copy()

    @property
    def finger_speed(self) -> float:
        return float(np.max(np.abs(self.data.qvel[self.finger_dof])))

    def grip_offset(self) -> np.ndarray:
        """Where what the fingers hold sits off the hand's centre line (world): half the fingers' difference along
        the closing axis (finger 1 opens along the site's +y, finger 2 along its -y)."""
        f1, f2 = self.fingers
        return 0.5 * (f1 - f2) * self.data.site_xmat[self.site].reshape(3, 3)[:, 1]

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.site_xpos[self.site].copy(), self.data.site_xmat[self.site].reshape(3, 3).copy()

    def pose_error(self, pos: np.ndarray, rot: np.ndarray) -> tuple[float, float]:
        p, r = self.pose()
        return float(np.linalg.norm(pos - p)), float(np.linalg.norm(rot_vec(rot @ r.T)))

    def reached(self, pos: np.ndarray, rot: np.ndarray, tol: float = 0.01, rot_tol: float = 0.08) -> bool:
        ep, er = self.pose_error(pos, rot)
        return ep < tol and er < rot_tol

    # -- control

    def _jacobian(self, data: mujoco.MjData) -> np.ndarray:
        mujoco.mj_jacSite(self.model, data, self._jacp, self._jacr, self.site)
        return np.vstack([self._jacp[:, self.dof], self._jacr[:, self.dof]])

    def step(self, cmd: Command) -> np.ndarray:
        """The joint step (rad) the command asks for: toward its joints, or toward its pose by IK."""
        return self.ik_step(cmd) if cmd.joints is None else self.joint_step(cmd.joints)

    def joint_step(self, target: np.ndarray) -> np.ndarray:
        """A straight step in joint space toward `target`, all joints arriving together, within the limits."""
        q = self.q
        dq = self.JOINT_GAIN * (np.clip(target, self.lo, self.hi) - q)
        dq /= max(1.0, float(np.max(np.abs(dq) / self._step_limit())))
        return np.clip(q + dq, self.lo, self.hi) - q

    def solve_ik(self, pos: np.ndarray, rot: np.ndarray, seed: np.ndarray) -> tuple[np.ndarray, float]:
        """A kinematic IK solution for the pose, from `seed`, within the joint limits, and its error (m + rad)."""
        d = self._scratch
        d.qpos[:] = self.data.qpos
        q, err = np.clip(seed, self.lo, self.hi), np.inf
        for _ in range(self.IK_ITERATIONS):
            d.qpos[self.qadr] = q
            mujoco.mj_kinematics(self.model, d)
            mujoco.mj_comPos(self.model, d)
            e = np.concatenate([pos - d.site_xpos[self.site], rot_vec(rot @ d.site_xmat[self.site].reshape(3, 3).T)])
            err = float(np.linalg.norm(e[:3]) + np.linalg.norm(e[3:]))
            if err < 1e-3:
                break
            jac = self._jacobian(d)
            dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), e)
            q = np.clip(q + np.clip(dq, -0.2, 0.2), self.lo, self.hi)
        return q, err

    def ik_step(self, cmd: Command) -> np.ndarray:
        """The joint step (rad) toward the commanded pose, within speed and joint limits."""
        p, r = self.pose()
        v = clip_norm(self.GAIN * (cmd.pos - p), self.V_MAX * cmd.speed)
        w = clip_norm(self.GAIN * rot_vec(cmd.rot @ r.T), self.W_MAX * cmd.speed)
        weight = np.array([1.0, 1.0, 1.0] + [cmd.rot_weight] * 3)
        jac = self._jacobian(self.data) * weight[:, None]
        pinv = jac.T @ np.linalg.inv(jac @ jac.T + self.DAMPING**2 * np.eye(6))
        q = self.q
        dq_max = self._step_limit()
        task = pinv @ (np.concatenate([v, w]) * weight)
        task /= max(1.0, float(np.max(np.abs(task) / dq_max)))  # keep the direction: scale the whole step
        null = (np.eye(7) - pinv @ jac) @ (self.POSTURE_GAIN * (self.posture - q))
        dq = task + self._headroom_share(task, null, dq_max) * null  # the posture only uses what the task leaves
        return np.clip(q + dq, self.lo, self.hi) - q

    def _step_limit(self) -> np.ndarray:
        """Per-joint step (rad) the actuators can make without saturating (bias-loaded joints have less)."""
        bias = self.data.qfrc_bias[self.dof] / self.kp
        return np.maximum(self.CTRL_MAX - np.abs(bias), 0.01) / self.step_gain

    @staticmethod
    def _headroom_share(task: np.ndarray, extra: np.ndarray, limit: np.ndarray) -> float:
        """The largest a in [0, 1] with |task + a * extra| <= limit on every joint."""
        room = np.where(extra > 0, limit - task, -limit - task)
        with np.errstate(divide="ignore", invalid="ignore"):
            share = np.where(np.abs(extra) > 1e-9, room / extra, np.inf)
        return float(np.clip(np.min(share), 0.0, 1.0))

    def action(self, q_obs: np.ndarray, dq: np.ndarray, grip: float) -> np.ndarray:
        """The env action that moves the arm by `dq` this step. The env anchors its target at the observed joint
        positions (`q_obs`), so the offset is computed from them."""
        bias = self.data.qfrc_bias[self.dof] / self.kp
        ctrl = self.q + self.step_gain * dq + bias
        vel = (ctrl - q_obs[:7]) / self.dt
        act = np.empty(9)
        act[:7] = (vel - self.act_mid[:7]) / self.act_rng[:7]
        act[7:] = grip
        return np.clip(act, -1.0, 1.0).astype(np.float32)

    def hold(self, q_obs: np.ndarray, grip: float = OPEN) -> np.ndarray:
        return self.action(q_obs, np.zeros(7), grip)
