"""Scripted experts of FrankaKitchen-v1's seven sub-tasks (`SUBTASK_EXPERTS`), and `SequenceExpert`, which chains
four of them.

Every expert reads the simulator (the env's `model` / `data`): handle sites, joint anchors and axes, body frames and
the env's own goal table give every waypoint; no world coordinate is written here. Each is a `SubtaskExpert`
(subtask.py), a state machine switching phases on what can be observed, and drives the arm through its
`ArmController` (control.py).

Sub-task motions:
    microwave, hinge cabinet   grasp the handle, pull it along the door's arc (closed loop on the hinge angle)
    slide cabinet              grasp the handle, slide it along the joint axis
    bottom / top burner        grasp the knob's bar, turn the hand about the knob's axis
    light switch               push the lever along its arc with the closed fingers (no grasp)
    kettle                     top-down grasp of the handle, lift, carry to the env's goal pose, set down
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np
from gymnasium_robotics.envs.franka_kitchen.kitchen_env import BONUS_THRESH, OBS_ELEMENT_INDICES

from dmil_deploy.envs.geometry import hand_frame, quat_wxyz_to_mat, rot_axis
from dmil_deploy.envs.kitchen.control import CLOSE, OPEN, ArmController, Command
from dmil_deploy.envs.kitchen.subtask import Jitter, Phase, SubtaskExpert

GRIP_DEPTH = 0.017  # the finger pads' centre lies this far beyond the end_effector site along the approach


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
        self.goal_pos, self.goal_rot = self.goal[:3].copy(), quat_wxyz_to_mat(self.goal[3:7])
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
