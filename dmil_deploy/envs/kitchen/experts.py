"""Scripted experts of FrankaKitchen-v1's seven sub-tasks, and `SequenceExpert`, which chains four of them.

Every expert reads the simulator (the env's `model` / `data`): handle sites, joint anchors and axes, body frames and
the env's own goal table give every waypoint; no world coordinate is written here. Each is a small state machine
whose phases switch on what can be observed (the hand reached its waypoint, the fingers settled, the joint reached
its goal), never on step counts.

The arm is driven by damped-least-squares IK on the `end_effector` site (a 6-d pose task, with a null-space pull to
the sub-task's posture, joint-limit clamping, and gravity feed-forward). The action maps to the simulator as the env
does it (franka_env.py): a in [-1, 1] -> velocity v = 2a rad/s (m/s for the fingers) -> position-actuator target
ctrl = q_observed + v * dt (dt = 0.08 s). The actuators are stiff P controllers (kp 870 / 120) on heavily damped
joints (100 / 10 N m s/rad), so a joint moves only part of the target offset in one step (1 - exp(-dt kp / damping))
and sags by gravity / kp: the expert scales its wanted joint step by the inverse of that share and adds
`qfrc_bias / kp`, reading kp, damping and the bias from the model.

Sub-task motions:
    microwave, hinge cabinet   grasp the handle, pull it along the door's arc (closed loop on the hinge angle)
    slide cabinet              grasp the handle, slide it along the joint axis
    bottom / top burner        grasp the knob's bar, turn the hand about the knob's axis
    light switch               push the lever along its arc with the closed fingers (no grasp)
    kettle                     top-down grasp of the handle, lift, carry to the env's goal pose, set down
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np
from gymnasium_robotics.envs.franka_kitchen.kitchen_env import BONUS_THRESH, OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES

ARM_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2")
EE_SITE = "end_effector"
GRIP_DEPTH = 0.017  # the finger pads' centre lies this far beyond the end_effector site along the approach
OPEN, CLOSE = 1.0, -1.0  # finger actions

# ----------------------------------------------------------------------------------------------- rotations


def rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of `angle` about the unit vector `axis` (Rodrigues)."""
    u = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def rot_vec(rot: np.ndarray) -> np.ndarray:
    """The rotation vector (axis * angle, angle in [0, pi]) of a rotation matrix."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot).reshape(9))
    if quat[0] < 0:
        quat = -quat
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


def hand_frame(approach: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    """The end_effector site's rotation whose z (approach) and y (the fingers' closing axis) are these."""
    z = approach / np.linalg.norm(approach)
    y = fingers - np.dot(fingers, z) * z
    y /= np.linalg.norm(y)
    return np.column_stack([np.cross(y, z), y, z])


def clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v if n <= limit else v * (limit / n)


# ----------------------------------------------------------------------------------------------- jitter


@dataclass(frozen=True)
class Jitter:
    """Per-episode variation of a demonstration: an offset of each sub-task's grasp point (in the hand's frame:
    x up the handle, y along the fingers' closing axis, z along the approach) and a speed scale."""

    offsets: dict[str, np.ndarray] = field(default_factory=dict)
    speed: float = 1.0

    @classmethod
    def draw(cls, rng: np.random.Generator, subtasks: list[str]) -> Jitter:
        # The closing axis gets the least: a 6.4 cm kettle handle leaves 7 mm each side of the open fingers.
        bound = np.array([0.005, 0.003, 0.005])
        offsets = {name: rng.uniform(-bound, bound) for name in subtasks}
        return cls(offsets, float(rng.uniform(0.85, 1.15)))

    def offset(self, subtask: str) -> np.ndarray:
        return self.offsets.get(subtask, np.zeros(3))


# ----------------------------------------------------------------------------------------------- the arm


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


# ----------------------------------------------------------------------------------------------- experts


Phase = Callable[[], Command | None]  # a phase's command this step, or None once it is complete


class SubtaskExpert:
    """A state machine over phases; each phase returns its command, or None when its exit condition holds."""

    APPROACH_TOL = (0.03, 0.15)  # m, rad: the pre-grasp point is passed through, not stopped at
    REACH_TOL = (0.01, 0.1)  # the close phase keeps tracking the grasp pose while the fingers close
    RETREAT_TOL = (0.025, 0.3)
    REACH_SPEED = 0.8  # share of the speed limits on the last few centimetres to the handle
    TRANSIT_TOL = 0.15  # rad (every joint): near enough the via configuration to go on in Cartesian space
    TRANSIT_BACK = 0.12  # m: the via-point lies this much further back than the pre-grasp point

    name: str
    posture: tuple[float, ...]  # the arm configuration family the sub-task is done in (null-space target)

    def __init__(self, name: str, arm: ArmController, jitter: Jitter) -> None:
        self.name, self.arm, self.jitter = name, arm, jitter
        self.goal = np.asarray(OBS_ELEMENT_GOALS[name], dtype=float)
        self.phases: list[Phase] = self.build_phases()
        self.index = 0
        self.memo: dict = {}  # what the phases measured (the grasp, where to retreat to, ...)

    def build_phases(self) -> list[Phase]:
        raise NotImplementedError

    @property
    def done(self) -> bool:
        return self.index >= len(self.phases)

    @property
    def phase_name(self) -> str:
        return "done" if self.done else self.phases[self.index].__name__.lstrip("_")

    def command(self) -> Command | None:
        """This step's command (advancing past completed phases), or None once every phase is complete."""
        while not self.done:
            cmd = self.phases[self.index]()
            if cmd is not None:
                return cmd
            self.index += 1
        return None

    def task_distance(self) -> float:
        return task_distance(self.arm.data, self.name)

    # -- helpers of the phases

    def go(self, pos: np.ndarray, rot: np.ndarray, grip: float, tol: tuple[float, float], speed: float = 1.0):
        """Move toward the pose; None once within `tol` (m, rad), or within twice it and stopped (something the hand
        touches holds it off)."""
        if self.arm.reached(pos, rot, *tol) or (self.arm.reached(pos, rot, 2 * tol[0], 2 * tol[1]) and self._stopped()):
            return None
        return Command(pos, rot, grip, speed=speed * self.jitter.speed)

    def _stopped(self) -> bool:
        p, last = self.arm.pose()[0], self.memo.get("last_pos")
        self.memo["last_pos"] = p
        return last is not None and float(np.linalg.norm(p - last)) < 0.001

    def fingers_settled(self) -> bool:
        """Closed on something (or on nothing): the fingers left the open position and stopped."""
        return float(np.max(self.arm.fingers)) < 0.037 and self.arm.finger_speed < 0.02

    def fingers_clear(self, grasp_width: float) -> bool:
        """Opened 8 mm past the grasp (or all but fully)."""
        return float(np.min(self.arm.fingers)) > min(grasp_width + 0.008, 0.036)

    def grip_lost(self) -> bool:
        """The fingers, closed on a handle, have closed on (almost) nothing: it slipped out."""
        return float(np.sum(self.arm.fingers)) < 0.5 * self.memo["grasp_sum"]

    def regrasp(self) -> None:
        """Start over from the approach (the handle's pose is read afresh)."""
        self.index = 0
        self.memo = {}

    def start_retreat(self, distance: float, direction: np.ndarray | None = None) -> None:
        """Remember where to back off to: `distance` from the hand, back along its approach (or along `direction`)."""
        p, r = self.arm.pose()
        self.memo["retreat"] = (p + distance * (-r[:, 2] if direction is None else direction), r)

    def _retreat(self) -> Command | None:
        pos, rot = self.memo["retreat"]
        return self.go(pos, rot, OPEN, self.RETREAT_TOL)

    def pre_grasp(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The pose the approach ends at, and the fingers' command on the way."""
        raise NotImplementedError

    def _transit(self) -> Command | None:
        """Joint-space move to the pre-grasp configuration of the sub-task's family (its posture seeds the IK):
        the Cartesian approach from wherever the last sub-task ended can stall at a joint limit in another
        family, this cannot."""
        pos, rot, grip = self.pre_grasp()
        if "transit" not in self.memo:  # a via-point further back on the approach line: clear of what is open
            via = pos - self.TRANSIT_BACK * rot[:, 2]
            self.memo["transit"] = self.arm.solve_ik(via, rot, np.asarray(self.posture, dtype=float))[0]
        target = self.memo["transit"]
        if float(np.max(np.abs(self.arm.q - target))) < self.TRANSIT_TOL:
            return None
        return Command(pos, rot, grip, joints=target)


OBJECT_QPOS = slice(9, 30)  # the objects' joint readings in qpos: the observation's object_qpos slot


def goal_distance(object_qpos: np.ndarray, name: str) -> np.ndarray:
    """The env's own completion measure of sub-task `name`, |qpos[its indices] - goal| (complete below
    BONUS_THRESH), from the objects' readings qpos[9:30]: one state's, or a [steps, 21] array of them."""
    indices = np.asarray(OBS_ELEMENT_INDICES[name]) - OBJECT_QPOS.start
    return np.linalg.norm(np.asarray(object_qpos)[..., indices] - OBS_ELEMENT_GOALS[name], axis=-1)


def task_distance(data: mujoco.MjData, name: str) -> float:
    """goal_distance in the simulator's present state."""
    return float(goal_distance(data.qpos[OBJECT_QPOS], name))


# ----------------------------------------------------------------------------------------------- articulated objects


@dataclass(frozen=True)
class ArticulationSpec:
    """How one articulated object is operated. Axes are in `frame_body`'s frame; the grasp point is the handle site
    moved by `offset` (same frame)."""

    joint: str
    handle_site: str
    frame_body: str
    approach: tuple[float, float, float]  # the hand's approach direction (into the object)
    fingers: tuple[float, float, float]  # the fingers' closing axis
    posture: tuple[float, ...]  # an IK seed / null-space posture of the family the motion is feasible in
    pitch: float = 0.0  # tilt of the approach downward about the closing axis (rad)
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    grasp: bool = True  # False: push with the closed fingers, placed `push_clearance` behind the handle
    push_clearance: float = 0.0
    press: float = 0.05  # while pushing, the hand's target lies this much closer than the stand-off
    turn_ratio: float = 1.0  # share of the joint's rotation the hand turns with
    follow_rot_weight: float = 1.0  # weight of the orientation while following (low: let reach win)
    lead: float = 0.15  # how far ahead of the joint (rad or m) the hand's target runs
    pre_distance: float = 0.09  # the pre-grasp point lies this far back along the approach
    retreat: float = 0.10
    # Done once within this share of BONUS_THRESH of the goal: the env counts the sub-task the first step it is within
    # the threshold (and we latch it), so stopping a little past it loses nothing and saves steps.
    done_fraction: float = 0.75


class ArticulationExpert(SubtaskExpert):
    """Grasp (or push) a handle, then move it along its joint's arc / axis in closed loop on the joint value."""

    def __init__(self, name: str, spec: ArticulationSpec, arm: ArmController, jitter: Jitter) -> None:
        self.spec = spec
        m = arm.model
        self.jid = m.joint(spec.joint).id
        self.hinge = m.jnt_type[self.jid] == mujoco.mjtJoint.mjJNT_HINGE
        self.qadr = int(m.jnt_qposadr[self.jid])
        self.site = m.site(spec.handle_site).id
        self.body = m.body(spec.frame_body).id
        self.posture = spec.posture
        super().__init__(name, arm, jitter)
        where = list(OBS_ELEMENT_INDICES[name]).index(self.qadr)  # the driven joint's entry in the env's goal
        self.target = float(self.goal[where])

    def build_phases(self) -> list[Phase]:
        return [self._transit, self._approach, self._reach, self._close, self._follow, self._release, self._retreat]

    # -- geometry read from the simulator

    @property
    def joint_value(self) -> float:
        return float(self.arm.data.qpos[self.qadr])

    def _motion_direction(self, point: np.ndarray) -> np.ndarray:
        """Where `point` (riding on the object) moves as the joint goes toward its goal (world, unit)."""
        d = self.arm.data
        axis = d.xaxis[self.jid]
        tangent = np.cross(axis, point - d.xanchor[self.jid]) if self.hinge else axis.copy()
        tangent *= np.sign(self.target - self.joint_value) or 1.0
        return tangent / np.linalg.norm(tangent)

    def _hand_rotation(self) -> np.ndarray:
        s, frame = self.spec, self.arm.data.xmat[self.body].reshape(3, 3)
        fingers = frame @ np.array(s.fingers)
        return rot_axis(fingers, -s.pitch) @ hand_frame(frame @ np.array(s.approach), fingers)

    def _contact_point(self) -> np.ndarray:
        """The point of the handle the fingers hold (or push), from the handle's current pose."""
        d = self.arm.data
        return d.site_xpos[self.site] + d.xmat[self.body].reshape(3, 3) @ np.array(self.spec.offset)

    def _hand_at(self, contact: np.ndarray, rot: np.ndarray, press: float = 0.0) -> np.ndarray:
        """The site position that holds `contact` between the finger pads, or for a push stands off behind it
        (against the way it will move; `press` less far: into it), jittered."""
        pos = contact - GRIP_DEPTH * rot[:, 2]
        if not self.spec.grasp:
            pos = pos - (self.spec.push_clearance - press) * self._motion_direction(contact)
        return pos + rot @ self.jitter.offset(self.name)

    def grasp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The site's pose at the grasp (or push start), from the handle's current pose."""
        rot = self._hand_rotation()
        return self._hand_at(self._contact_point(), rot), rot

    # -- phases

    def pre_grasp(self) -> tuple[np.ndarray, np.ndarray, float]:
        pos, rot = self.grasp_pose()
        return pos - self.spec.pre_distance * rot[:, 2], rot, OPEN if self.spec.grasp else CLOSE

    def _approach(self) -> Command | None:
        pos, rot, grip = self.pre_grasp()
        return self.go(pos, rot, grip, self.APPROACH_TOL)

    def _reach(self) -> Command | None:
        pos, rot = self.grasp_pose()
        return self.go(pos, rot, OPEN if self.spec.grasp else CLOSE, self.REACH_TOL, self.REACH_SPEED)

    def _close(self) -> Command | None:
        if self.spec.grasp and not self.fingers_settled():
            pos, rot = self.grasp_pose()
            return Command(pos, rot, CLOSE)
        p, r = self.arm.pose()
        fingers = self.arm.fingers
        self.memo.update(grasp_width=float(np.min(fingers)), grasp_sum=float(np.sum(fingers)))
        self.memo.update(p0=p, r0=r, theta0=self.joint_value)
        self.memo["frame0"] = self._frame()
        return None

    def _frame(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.arm.data
        return d.xpos[self.body].copy(), d.xmat[self.body].reshape(3, 3).copy()

    def _follow(self) -> Command | None:
        s, d = self.spec, self.arm.data
        theta = self.joint_value
        if self.task_distance() < s.done_fraction * BONUS_THRESH:
            return None
        # A grasp converges on the goal; a push keeps pressing (its lead must outrun the fingers' stand-off).
        togo = self.target - theta
        lead = float(np.clip(togo, -s.lead, s.lead)) if s.grasp else float(np.copysign(s.lead, togo))
        if s.grasp and self.grip_lost():
            self.regrasp()
            return self.command()
        rot = self.memo["r0"]
        if self.hinge:
            # the hand turns with the object as it is (not with the lead: turning ahead twists the grip off)
            rot = rot_axis(d.xaxis[self.jid], s.turn_ratio * (theta - self.memo["theta0"])) @ rot
        if s.grasp:  # the held point rides with the object (from the body's pose), moved on by `lead`
            body_p0, body_r0 = self.memo["frame0"]
            body_p, body_r = self._frame()
            pos = self._moved(body_p + body_r @ (body_r0.T @ (self.memo["p0"] - body_p0)), lead)
            pos = pos + self.arm.grip_offset()  # keep the handle centred: the fingers yield one by one
        else:  # stand behind the contact point moved on by `lead`, pressed in: the fingers push it along
            pos = self._hand_at(self._moved(self._contact_point(), lead), rot, press=s.press)
        return Command(pos, rot, CLOSE, rot_weight=s.follow_rot_weight, speed=self.jitter.speed)

    def _moved(self, point: np.ndarray, lead: float) -> np.ndarray:
        """`point` carried along by the joint moving `lead` further."""
        d = self.arm.data
        axis = d.xaxis[self.jid]
        if not self.hinge:
            return point + lead * axis
        anchor = d.xanchor[self.jid]
        return anchor + rot_axis(axis, lead) @ (point - anchor)

    def _release(self) -> Command | None:
        p, r = self.arm.pose()
        if not self.spec.grasp or self.fingers_clear(self.memo["grasp_width"]):
            self.start_retreat(self.spec.retreat)
            return None
        return Command(p, r, OPEN)


# ----------------------------------------------------------------------------------------------- the kettle


@dataclass(frozen=True)
class KettleSpec:
    body: str = "kettle"
    handle_site: str = "kettle_site"
    posture: tuple[float, ...] = (-0.37, -0.79, 2.43, -2.69, -0.93, 0.49, 1.44)
    pre_distance: float = 0.09  # the pre-grasp point lies this far back along the approach
    lift: float = 0.06
    place_height: float = 0.01  # release this far above the goal pose
    open_width: float = 0.037  # m per finger: let go only this open (the 6.4 cm handle leaves 7 mm each side)
    retreat: float = 0.10


class KettleExpert(SubtaskExpert):
    """Grasp the kettle's handle from the front, the fingers closing vertically (the lower finger carries the weight),
    lift, carry to the env's goal pose (the top-left burner), set it down, let go."""

    def __init__(self, name: str, spec: KettleSpec, arm: ArmController, jitter: Jitter) -> None:
        self.spec = spec
        self.body = arm.model.body(spec.body).id
        self.site = arm.model.site(spec.handle_site).id
        self.posture = spec.posture
        super().__init__(name, arm, jitter)
        goal_quat = self.goal[3:7]
        goal_rot = np.zeros(9)
        mujoco.mju_quat2Mat(goal_rot, goal_quat / np.linalg.norm(goal_quat))
        self.goal_pos, self.goal_rot = self.goal[:3].copy(), goal_rot.reshape(3, 3)
        self.up = np.array([0.0, 0.0, 1.0])

    def build_phases(self) -> list[Phase]:
        return [self._transit, self._approach, self._reach, self._close, self._lift, self._carry, self._lower,
                self._release, self._retreat]  # fmt: skip

    def _kettle(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.arm.data
        return d.xpos[self.body].copy(), d.xmat[self.body].reshape(3, 3).copy()

    def grasp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The handle runs along the kettle's x; the hand comes along the kettle's y, fingers closing vertically."""
        _, kettle_rot = self._kettle()
        rot = hand_frame(kettle_rot[:, 1], self.up)
        pos = self.arm.data.site_xpos[self.site] - GRIP_DEPTH * rot[:, 2]
        return pos + rot @ self.jitter.offset(self.name), rot

    def _hand_for_kettle(self, kettle_pos: np.ndarray, kettle_rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where the hand goes to hold the kettle at this pose (the grasp measured when the fingers closed)."""
        hand_p, hand_r = self.memo["hand_in_kettle"]
        return kettle_pos + kettle_rot @ hand_p, kettle_rot @ hand_r

    # -- phases

    def pre_grasp(self) -> tuple[np.ndarray, np.ndarray, float]:
        pos, rot = self.grasp_pose()
        return pos - self.spec.pre_distance * rot[:, 2], rot, OPEN

    def _approach(self) -> Command | None:
        pos, rot, grip = self.pre_grasp()
        return self.go(pos, rot, grip, self.APPROACH_TOL)

    def _reach(self) -> Command | None:
        pos, rot = self.grasp_pose()
        return self.go(pos, rot, OPEN, self.REACH_TOL, self.REACH_SPEED)

    def _close(self) -> Command | None:
        if not self.fingers_settled():
            pos, rot = self.grasp_pose()
            return Command(pos, rot, CLOSE)
        kettle_p, kettle_r = self._kettle()
        p, r = self.arm.pose()
        fingers = self.arm.fingers
        self.memo.update(grasp_width=float(np.min(fingers)), grasp_sum=float(np.sum(fingers)), z0=kettle_p[2])
        self.memo["hand_in_kettle"] = (kettle_r.T @ (p - kettle_p), kettle_r.T @ r)
        return None

    def _lift(self) -> Command | None:
        kettle_p, kettle_r = self._kettle()
        if kettle_p[2] > self.memo["z0"] + 0.6 * self.spec.lift:
            return None
        lifted = np.array([kettle_p[0], kettle_p[1], self.memo["z0"] + self.spec.lift])
        return Command(*self._hand_for_kettle(lifted, kettle_r), CLOSE, speed=self.jitter.speed)

    def _carry(self) -> Command | None:
        kettle_p, _ = self._kettle()
        over = self.goal_pos + self.spec.lift * self.up
        if np.linalg.norm(kettle_p[:2] - over[:2]) < 0.02:
            return None
        return Command(*self._hand_for_kettle(over, self.goal_rot), CLOSE, speed=self.jitter.speed)

    def _lower(self) -> Command | None:
        kettle_p, _ = self._kettle()
        if kettle_p[2] < self.goal_pos[2] + self.spec.place_height + 0.01:
            return None
        place = self.goal_pos + self.spec.place_height * self.up
        return Command(*self._hand_for_kettle(place, self.goal_rot), CLOSE, speed=0.7 * self.jitter.speed)

    def _release(self) -> Command | None:
        p, r = self.arm.pose()
        if float(np.min(self.arm.fingers)) > self.spec.open_width:  # the handle fills the hand: open it fully
            self.start_retreat(self.spec.retreat)
            return None
        return Command(p, r, OPEN)


# ----------------------------------------------------------------------------------------------- the table

_FRONT = {"approach": (0.0, 1.0, 0.0), "fingers": (1.0, 0.0, 0.0)}  # a body whose y points into the object
_KNOB = {"approach": (0.0, 0.0, -1.0), "fingers": (1.0, 0.0, 0.0)}  # knob bodies: z points out, toward the arm

ARTICULATIONS: dict[str, ArticulationSpec] = {
    "microwave": ArticulationSpec(
        "microwave", "microhandle_site", "microdoorroot", **_FRONT, pitch=0.6, offset=(0.0, 0.015, 0.075),
        turn_ratio=0.5, posture=(-0.85, -1.1, 1.96, -2.1, 0.51, 1.5, 0.84),
    ),
    "hinge cabinet": ArticulationSpec(
        "right_hinge_cabinet", "hinge_site2", "hingerightdoor", **_FRONT, offset=(0.0, 0.015, 0.0), turn_ratio=0.3,
        lead=0.25, posture=(-0.93, -1.02, 1.11, -1.44, 0.12, 0.9, 0.78),
    ),
    "slide cabinet": ArticulationSpec(
        "slide_cabinet", "slide_site", "slidelink", approach=(0.0, 1.0, 0.0), fingers=(0.0, 0.0, 1.0), grasp=False,
        push_clearance=0.05, lead=0.04, posture=(-0.23, -0.93, 0.39, -2.3, -0.08, 1.41, -1.18),
    ),
    "bottom burner": ArticulationSpec(
        "knob_Joint_2", "knob2_site", "knob 2", **_KNOB, pitch=0.6, offset=(0.0, -0.035, 0.035), grasp=False,
        push_clearance=0.046, lead=0.15,
        posture=(-0.62, -1.22, 0.92, -2.51, 1.01, 0.9, -0.21),
    ),
    "top burner": ArticulationSpec(
        "knob_Joint_4", "knob4_site", "knob 4", **_KNOB, pitch=0.35, offset=(0.0, 0.035, 0.035), grasp=False,
        push_clearance=0.046, lead=0.15,
        posture=(-0.62, -1.21, 0.88, -2.24, 0.75, 0.96, 0.09),
    ),
    "light switch": ArticulationSpec(
        "light_switch", "light_site", "lightswitchroot", approach=(0.0, 1.0, 0.0), fingers=(0.0, 0.0, 1.0),
        offset=(0.014, -0.033, 0.008), grasp=False, push_clearance=0.055, lead=0.15,
        posture=(-0.65, -1.31, 1.15, -2.66, -0.26, 1.79, -0.24),
    ),
}  # fmt: skip


def _articulation(name: str) -> Callable[[ArmController, Jitter], SubtaskExpert]:
    return lambda arm, jitter: ArticulationExpert(name, ARTICULATIONS[name], arm, jitter)


SUBTASK_EXPERTS: dict[str, Callable[[ArmController, Jitter], SubtaskExpert]] = {
    **{name: _articulation(name) for name in ARTICULATIONS},
    "kettle": lambda arm, jitter: KettleExpert("kettle", KettleSpec(), arm, jitter),
}


# ----------------------------------------------------------------------------------------------- sequences


class SequenceExpert:
    """Four (or any number of) sub-task experts in order; between two, the hand backs off to a safe via-point."""

    def __init__(self, arm: ArmController, subtasks: list[str], jitter: Jitter) -> None:
        self.arm = arm
        self.experts = [SUBTASK_EXPERTS[name](arm, jitter) for name in subtasks]
        self.index = 0

    @property
    def current(self) -> SubtaskExpert | None:
        return self.experts[self.index] if self.index < len(self.experts) else None

    def act(self, q_obs: np.ndarray) -> np.ndarray:
        while (expert := self.current) is not None:
            cmd = expert.command()
            if cmd is not None:
                self.arm.posture = np.clip(np.asarray(expert.posture, float), self.arm.lo, self.arm.hi)
                return self.arm.action(q_obs, self.arm.step(cmd), cmd.grip)
            self.index += 1
        return self.arm.hold(q_obs)
