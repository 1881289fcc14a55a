"""An optional limit on how much a served action may change from one step to the next (`dmil-server
--max-action-delta`, off by default; docs/deployment.md, "Safety").

Each limited channel's change from the robot's reference, the last action the server served it, is clipped to
+-delta, after the policy's clip to the action bounds, and the result is clipped to the bounds again (the bounds
win). One value limits every motion channel (velocity, delta and absolute; on an absolute channel it limits the step
from the last target applied) and leaves the gripper channels (the spec's `channels.gripper`) free: a gripper command
is binary, and a ramped one would half-close the hand. A comma list gives one delta per action channel, the grippers'
included (`inf`: not limited).

The reference is the robot's last served action (what its controller was last told), so that a version switch
(adaptation, rollback) while the robot moves cannot make it jump. Where there is none (a robot just registered, or
restored at a restart) it is the hold action (on an absolute channel, the joint's reading in the observation), and a
stop sets it to the hold action (what a stopped robot is served), so that a robot that was stopped starts again from
rest. A stopped robot's hold action itself is never limited.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def parse_max_action_delta(text: str | None) -> tuple[float, ...] | None:
    """`X` (every motion channel) or `X1,X2,...` (one per action channel; `inf`: not limited), each > 0; None or ""
    is no limit. Raises ValueError saying what is wrong."""
    if text is None or not text.strip():
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{text!r} is not a number or a comma list of numbers") from None
    if any(math.isnan(v) or v <= 0 for v in values):
        raise ValueError(f"{text!r}: every delta must be a number above 0 (inf: no limit)")
    return values


class RateLimit:
    """The server's limit, the same for every robot: `deltas` as parsed by `parse_max_action_delta`."""

    def __init__(self, deltas: tuple[float, ...]) -> None:
        self.deltas = deltas
        # by spec (its id, the spec held so that the id is not reused): two bundles of one name may have two
        self._per_spec: dict[int, tuple[dict, np.ndarray, np.ndarray, np.ndarray]] = {}

    def check(self, specs: dict[str, dict[str, Any]]) -> None:
        """Refuse (ValueError) a per-channel list whose length is not a loaded model's act_dim."""
        if len(self.deltas) == 1:
            return
        for name, spec in specs.items():
            if len(self.deltas) != spec["act_dim"]:
                raise ValueError(
                    f"{len(self.deltas)} values given; model {name!r} has {spec['act_dim']} action channels (give one "
                    "value, or one per channel)"
                )

    def channel_deltas(self, spec: dict[str, Any]) -> np.ndarray:
        """The delta of each action channel of this model (inf: not limited)."""
        act_dim = spec["act_dim"]
        if len(self.deltas) != 1:
            return np.asarray(self.deltas, np.float64)
        deltas = np.full(act_dim, self.deltas[0], np.float64)
        deltas[list(spec["channels"]["gripper"])] = np.inf
        return deltas

    def _model(self, model: str, spec: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cached = self._per_spec.get(id(spec))
        if cached is None:
            low, high = (np.asarray(spec["act_bounds"][k], np.float64) for k in ("low", "high"))
            cached = self._per_spec[id(spec)] = (spec, self.channel_deltas(spec), low, high)
        return cached[1:]

    def limit(
        self, model: str, spec: dict[str, Any], action: np.ndarray, reference: np.ndarray
    ) -> tuple[np.ndarray, bool]:
        """`action` (of `model`, whose spec this is) with each channel's change from `reference` clipped to its
        delta, then to the action bounds; and whether that changed it."""
        deltas, low, high = self._model(model, spec)
        ref = np.asarray(reference, np.float64)
        limited = np.clip(np.clip(action.astype(np.float64), ref - deltas, ref + deltas), low, high)
        out = limited.astype(np.float32)
        return out, not np.array_equal(out, action)
