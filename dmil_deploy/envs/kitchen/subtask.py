"""What every kitchen sub-task expert is: `SubtaskExpert`, a small state machine whose phases switch on what can be
observed (the hand reached its waypoint, the fingers settled, the joint reached its goal), never on step counts, with
the phases and tests the sub-tasks share (the joint-space transit, the retreat, the fingers' state); and `Jitter`, the
per-episode variation of a demonstration. The sub-tasks' own experts are in experts.py.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_GOALS

from dmil_deploy.envs.kitchen.completion import task_distance
from dmil_deploy.envs.kitchen.control import OPEN, ArmController, Command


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
