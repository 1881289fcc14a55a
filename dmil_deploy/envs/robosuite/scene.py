"""What the Panda experts read of a robosuite task: `Scene`, the small interface the adapter provides (the experts
depend on it, not on the adapter, which builds them)."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np


class Scene(Protocol):
    """One robosuite Panda task's simulator and the ids of what its expert reads."""

    env: Any  # the robosuite env: the task's objects, bins, pegs, joint addresses
    sim: Any  # its MjSim
    site_id: int  # the grip site
    base_id: int  # the robot's base body
    q7_addr: int  # qpos address of the wrist joint
    finger_qvel_addrs: list[int]
    a_id: int  # object A's body
    b_id: int | None  # object B's body, None where B is a fixed target or absent

    def pose(self, body_id: int) -> tuple[np.ndarray, np.ndarray]:
        """A body's position and quaternion (x, y, z, w)."""
        ...
