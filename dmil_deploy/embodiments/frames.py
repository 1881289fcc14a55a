"""What demonstration generation needs to know of an embodiment: which observation slots are positions of the hand,
of an object or of the goal (a slot's `frame`), which hold the previous step's value (`previous`), and what the
action channels do to the hand (`action_model`). docs/embodiments.md#frames-and-the-action-model."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

# A position frame: the hand, object n (from 1), or the goal. A slot may also hold the difference of two of them
# ("hand-object:1": the hand's position minus object 1's, robosuite's object_*_to_eef_pos), or the action channels
# themselves ("action", with `previous`: the action executed at the step before).
POSITION = re.compile(r"hand|goal|object:[1-9][0-9]?", re.ASCII)
ACTION_FRAME = "action"


def frame_parts(frame: str) -> tuple[str, ...]:
    """The position frames a slot's frame is made of: ("hand",), ("hand", "object:1") for a difference, () for the
    action frame. ValueError when it is none of these."""
    if frame == ACTION_FRAME:
        return ()
    parts = tuple(frame.split("-"))
    if len(parts) in (1, 2) and all(POSITION.fullmatch(p) for p in parts) and len(set(parts)) == len(parts):
        return parts
    raise ValueError(
        f"frame {frame!r}: give 'hand', 'object:N' (N from 1), 'goal', a difference of two of them ('hand-object:1'), "
        "or 'action'"
    )


@dataclass(frozen=True)
class ActionModel:
    """The hand moves by action[hand_displacement] / scale per step (Meta-world's mocap: 100; robosuite's OSC_POSE:
    20, its 0.05 m per unit); the other channels are carried over unchanged by generation."""

    hand_displacement: tuple[int, ...]
    scale: float

    def to_dict(self) -> dict[str, Any]:
        return {"hand_displacement": list(self.hand_displacement), "scale": self.scale}


def action_model_from(value: Any, n_actions: int, fail) -> ActionModel:
    """An `action_model` object of a file or a spec, checked (`fail(message)` makes the error to raise)."""
    if not isinstance(value, dict) or set(value) != {"hand_displacement", "scale"}:
        raise fail("'action_model' must be an object {\"hand_displacement\": [channel, ...], \"scale\": number}")
    channels, scale = value["hand_displacement"], value["scale"]
    if not isinstance(channels, list) or not channels or not all(type(c) is int for c in channels):
        raise fail("'action_model.hand_displacement' must list action channel indices, one per hand axis")
    if len(set(channels)) != len(channels) or not all(0 <= c < n_actions for c in channels):
        raise fail(f"'action_model.hand_displacement' must name distinct channels in [0, {n_actions - 1}]")
    if not isinstance(scale, int | float) or isinstance(scale, bool) or not math.isfinite(scale) or scale <= 0:
        raise fail("'action_model.scale' must be a number above 0 (action units per unit of hand displacement)")
    return ActionModel(tuple(channels), float(scale))


def check_frames(emb) -> None:
    """Refuse frames that generation could not use (ValueError naming the slot): an unknown frame, a position frame
    on a slot of another size than the hand's, a frame declared twice, `previous` without a frame, an action model
    moving a gripper channel or with another number of channels than the hand slot has."""
    fail = f"embodiment {emb.name}:"
    dims, frames = dict(emb.obs_keys), dict(emb.obs_frames)
    for key in [k for k, _ in emb.obs_frames] + list(emb.obs_previous):
        if key not in dims:
            raise ValueError(f"{fail} a frame names the slot {key!r}, which it does not have")
    current: dict[str, str] = {}
    for key, frame in emb.obs_frames:
        try:
            parts = frame_parts(frame)
        except ValueError as err:
            raise ValueError(f"{fail} observation slot {key!r}: {err}") from None
        if not parts and key not in emb.obs_previous:
            raise ValueError(f"{fail} observation slot {key!r}: the 'action' frame is the previous action ('previous')")
        size = len(emb.act_names) if not parts else 3
        if dims[key] != size:
            raise ValueError(f"{fail} observation slot {key!r} of frame {frame!r} must have {size} values")
        if key not in emb.obs_previous:
            if frame in current:
                raise ValueError(f"{fail} slots {current[frame]!r} and {key!r} are both the current {frame!r}")
            current[frame] = key
    for key in emb.obs_previous:
        if key not in frames:
            raise ValueError(f"{fail} observation slot {key!r}: 'previous' needs the slot's 'frame'")
    model = emb.action_model
    if model is not None and set(model.hand_displacement) & set(emb.gripper_channels):
        raise ValueError(f"{fail} the action model's hand displacement names a gripper channel")
    if model is not None and len(model.hand_displacement) != 3:
        raise ValueError(f"{fail} the action model's hand displacement must name 3 channels (x, y, z)")
