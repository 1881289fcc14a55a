"""A robot as the server holds it: its binding, the policy it is served by (`Active`, one reference), its locks and
its live figures. The registry (server/registry.py) creates, changes and persists robots."""

from __future__ import annotations

import re
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dmil_deploy.deploy.bundle import Bundle
from dmil_deploy.deploy.hierarchy_policy import HierarchyPolicy
from dmil_deploy.protocol import new_reply_key
from server.errors import ServerError
from server.live import RobotLive

ROBOT_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")  # matched with fullmatch (`$` would let a final newline through)


@dataclass
class Active:
    """What a robot is served by, swapped as one reference (atomic under the GIL)."""

    version: int
    policy: HierarchyPolicy

    @property
    def bundle(self) -> Bundle:
        """The bundle the policy was made from: its spec is the robot's, whatever the name serves since."""
        return self.policy.bundle


@dataclass
class Robot:
    robot_id: str
    model: str | None
    active: Active | None  # None only for a failed robot
    stopped: bool = False
    adapting: bool = False
    history: list[dict[str, Any]] = field(default_factory=list)
    last_action: np.ndarray | None = None  # what the robot was last sent (its gripper and absolute values are held)
    failure: str | None = None  # why a restored robot is set aside (it is then never served)
    reply_key: str = field(default_factory=new_reply_key, repr=False)  # signs its replies (protocol.sign)
    deleted: bool = False
    recording: bool | None = None  # the flight recorder (server/recorder.py): None follows the server's --record
    lock: threading.Lock = field(default_factory=threading.Lock)  # the adapting claim
    ops: threading.Lock = field(default_factory=threading.Lock)  # one lifecycle operation at a time
    # last_action is read and replaced under it, by this robot's act replies and its stop: one robot's acts never
    # wait on another's, and a stop's hold reference is never overwritten by a reply computed before the stop
    act_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    live: RobotLive = field(default_factory=RobotLive, repr=False)  # what the operator page shows (server/live.py)

    @contextmanager
    def adapting_claim(self) -> Iterator[None]:
        """One adaptation of this robot at a time: a second one while the first runs is refused (409 adapting)."""
        with self.lock:
            if self.adapting:
                raise ServerError(409, "adapting", f"robot {self.robot_id!r} is already adapting; one at a time")
            self.adapting = True
        try:
            yield
        finally:
            self.adapting = False

    @property
    def state(self) -> str:
        if self.failure is not None:
            return "failed"
        return "stopped" if self.stopped else ("adapting" if self.adapting else "serving")

    def describe(self) -> dict[str, Any]:
        out = {
            "robot_id": self.robot_id,
            "model": self.model,
            "version": self.active.version if self.active else None,
            "bundle": self.active.bundle.digest if self.active else None,  # the content hash of its bundle
            "state": self.state,
            "stopped": self.stopped,
            "backend": self.active.policy.backend if self.active else None,
            "history": self.history,
        }
        if self.failure is not None:
            out["reason"] = self.failure
        return out


def usable(robot: Robot) -> Robot:
    if robot.failure is not None:
        raise ServerError(
            409,
            "robot_failed",
            f"robot {robot.robot_id!r} was set aside at start-up ({robot.failure}); DELETE it to start over",
        )
    return robot


def check_robot_id(robot_id: Any) -> None:
    if not isinstance(robot_id, str) or not ROBOT_ID.fullmatch(robot_id):
        raise ServerError(422, "bad_robot_id", f"robot id {robot_id!r:.80} must match [A-Za-z0-9_-]{{1,64}}")
