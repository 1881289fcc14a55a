"""The one policy interface: whatever drives an arm, local or remote. The adapted hierarchy
(`deploy.hierarchy_policy.HierarchyPolicy`), the robot's Zenoh client (`client.RemotePolicy`) and the scripted experts
(`envs.rollout.ExpertPolicy`) all implement it, and the one episode loop (`envs.rollout.run_episode`) takes any of
them. Needs only numpy: a robot computer imports it."""

from __future__ import annotations

from typing import Protocol

import numpy as np


class Policy(Protocol):
    def act(self, obs: np.ndarray) -> tuple[np.ndarray, int]:
        """One observation -> (the action to execute, the chosen sub-skill; -1 where there is none)."""
        ...

    def reset(self) -> None:
        """A new episode starts (policies that keep state across steps clear it)."""
        ...
