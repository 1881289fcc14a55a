"""The `Embodiment` record: a robot's observation layout, its action channels and what each channel's hold is."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dmil_deploy.embodiments.frames import ActionModel, check_frames
from dmil_deploy.embodiments.objects import SceneObject

FILE_FORMAT = "dmil-embodiment/1"
MIN_STD = 1e-3  # the normaliser's least std (data/demos.py) where an embodiment sets no floor


@dataclass(frozen=True)
class SlotKind:
    """What the values of a kind of observation slot can be, for the observation limits: the least margin the limits
    keep beyond the training range, in the slot's own units, and the range the values physically have (the limits
    never reach past it)."""

    least_margin: float = 0.0
    low: float = -math.inf
    high: float = math.inf


# The observation limits are the training range widened by 10 training stds (deploy/bundle.py). Where a channel
# barely moved in training (an object that never turned) its std is a floor of 1e-3 and the limits are a few
# hundredths wide, so a cube turned a little more than the training cubes were would be refused; these kinds keep a
# least margin instead. A unit quaternion's or a rotation matrix's components lie in [-1, 1]; 0.1 past the training
# range is a turn of about 6-11 degrees more than training saw, while a 30-degree turn of an object that never
# turned (0.26 on a quaternion component) stays refused. Set on the training tasks' expert demonstrations
# (experiments/obs-limits).
SLOT_KINDS = {
    "quaternion": SlotKind(0.1, -1.0, 1.0),
    "rotation": SlotKind(0.1, -1.0, 1.0),
}


def dimension_names(obs_keys) -> list[str]:
    """"key[i]" per observation dimension ("key" alone for a one-value slot): how a file names one dimension."""
    return [f"{key}[{i}]" if dim > 1 else key for key, dim in obs_keys for i in range(dim)]


def plain_kinds(count: int, grippers) -> tuple[str, ...]:
    """What channels named without kinds are: gripper where `grippers` lists them, velocity elsewhere."""
    return tuple("gripper" if c in grippers else "velocity" for c in range(count))


# What an action channel commands, and so what holding it means when no fresh action arrives (docs/embodiments.md):
# a velocity or a displacement is held by zero; an absolute target by the last target the robot applied (before any,
# the robot's own reading of that joint: zero would send the arm across its workspace); a gripper by its last
# command (a zero there could open the hand).
ACTION_KINDS = ("velocity", "delta", "absolute", "gripper")
HELD_AT = {
    "velocity": "zero (the hold_action value)",
    "delta": "zero (the hold_action value)",
    "absolute": "the last action applied; before any, the reading of its observation dimension",
    "gripper": "the last command; before any, the hold_action value",
}


@dataclass(frozen=True)
class Embodiment:
    name: str
    obs_keys: tuple[tuple[str, int], ...]  # (key, dim) in observation order
    act_names: tuple[str, ...]
    motion_channels: tuple[int, ...]
    gripper_channels: tuple[int, ...]
    hold_action: tuple[float, ...]
    version: int = 1
    # The least std the normaliser gives a slot's dimensions, in the slot's units ({} : MIN_STD everywhere). A slot
    # that may not move in training (an object no training demonstration touches) is then read on the scale of
    # its motion when a demonstration moves it, and its observation limits (training range +- 10 stds) span that
    # motion: a std of 1e-4 from sensor noise alone would refuse every such demonstration.
    obs_std_floor: tuple[tuple[str, float], ...] = ()
    # The kind of each slot that has one (SLOT_KINDS): a least margin and a physical range for its limits.
    obs_kinds: tuple[tuple[str, str], ...] = ()
    # A slot's own least margin of its observation limits beyond the training range, in its units (the larger of
    # this and its kind's applies): how a user widens the limits of a slot their new tasks move further.
    obs_least_margin: tuple[tuple[str, float], ...] = ()
    about: str = ""  # what the layout is and why, for people (the file's "about")
    # The name under which a demonstration file holds a slot, where it is not the slot's key (an .hdf5's obs/<name>,
    # a LeRobot .parquet's column): POST /adapt reads an upload's slots by these names.
    obs_source_keys: tuple[tuple[str, str], ...] = ()
    # Each action channel's kind (ACTION_KINDS); () : "gripper" on the gripper channels, "velocity" elsewhere (what a
    # file whose actions are plain names means).
    action_kinds: tuple[str, ...] = ()
    # Per action channel: the observation dimension (an index) that reads an absolute channel's joint, else None.
    action_readings: tuple[int | None, ...] = ()
    # Per action channel: its declared physical (low, high), else None (the data's range, widened, is used).
    action_limits: tuple[tuple[float, float] | None, ...] = ()
    # What demonstration generation needs (frames.py): each position slot's frame ("hand", "object:1", "goal", ...),
    # the slots holding the previous step's value of their frame, and what the action channels do to the hand.
    # None of them: no generation for this robot.
    obs_frames: tuple[tuple[str, str], ...] = ()
    obs_previous: tuple[str, ...] = ()
    action_model: ActionModel | None = None
    # The scene's objects the slots read (objects.py), each with its dimensions' physical range: what meta-training's
    # randomisation of the objects a demonstration does not touch draws from (data/untouched.py). (): none declared.
    scene_objects: tuple[SceneObject, ...] = ()

    def __post_init__(self) -> None:
        slots = {key for key, _ in self.obs_keys}
        named = (("obs_std_floor", self.obs_std_floor), ("obs_kinds", self.obs_kinds))
        others = (("obs_least_margin", self.obs_least_margin), ("source_key", self.obs_source_keys))
        objects = tuple((o.slot, o.name) for o in self.scene_objects)
        for what, pairs in (*named, *others, ("objects", objects)):
            unknown = sorted({key for key, _ in pairs} - slots)
            if unknown:
                raise ValueError(f"embodiment {self.name}: {what} names slots it does not have: {unknown}")
        bad = sorted({kind for _, kind in self.obs_kinds} - set(SLOT_KINDS))
        if bad:
            raise ValueError(f"embodiment {self.name}: unknown slot kinds {bad}; known: {sorted(SLOT_KINDS)}")
        self._check_actions()
        check_frames(self)

    @property
    def generates(self) -> bool:
        """Whether demonstrations can be generated for this robot: it declares an action model and the hand's slot."""
        return self.action_model is not None and any(
            frame == "hand" and key not in self.obs_previous for key, frame in self.obs_frames
        )

    def _check_actions(self) -> None:
        """Fill the per-channel defaults and refuse kinds that disagree with the gripper channels or lack a reading."""
        n = len(self.act_names)
        kinds = self.action_kinds or plain_kinds(n, self.gripper_channels)
        object.__setattr__(self, "action_kinds", kinds)
        object.__setattr__(self, "action_readings", self.action_readings or (None,) * n)
        object.__setattr__(self, "action_limits", self.action_limits or (None,) * n)
        fail = f"embodiment {self.name}:"
        if not len(kinds) == len(self.action_readings) == len(self.action_limits) == n:
            raise ValueError(f"{fail} action kinds, readings and limits must each have one entry per channel ({n})")
        unknown = sorted(set(kinds) - set(ACTION_KINDS))
        if unknown:
            raise ValueError(f"{fail} unknown action kinds {unknown}; known: {list(ACTION_KINDS)}")
        grippers = tuple(c for c, kind in enumerate(kinds) if kind == "gripper")
        if grippers != tuple(sorted(self.gripper_channels)):
            raise ValueError(f"{fail} the gripper channels {list(self.gripper_channels)} disagree with the channels "
                             f"of kind gripper {list(grippers)}")  # fmt: skip
        for c, (kind, reading) in enumerate(zip(kinds, self.action_readings, strict=True)):
            if (kind == "absolute") != (reading is not None):
                raise ValueError(f"{fail} action channel {c} ({self.act_names[c]}): an absolute channel names the "
                                 "observation dimension that reads its joint, and only an absolute one")  # fmt: skip
            if reading is not None and not 0 <= reading < self.obs_dim:
                raise ValueError(f"{fail} action channel {c}: reading {reading} is not an observation dimension")

    @property
    def key(self) -> str:
        """name/version, as bundle specs record it."""
        return f"{self.name}/{self.version}"

    @property
    def obs_dim(self) -> int:
        return sum(dim for _, dim in self.obs_keys)

    @property
    def slices(self) -> dict[str, slice]:
        """Where each key lies in the observation vector."""
        out, start = {}, 0
        for key, dim in self.obs_keys:
            out[key], start = slice(start, start + dim), start + dim
        return out

    def dims_of(self, slots) -> np.ndarray:
        """The observation dimensions of these slots, in the order given."""
        slices = self.slices
        return np.concatenate([np.arange(slices[k].start, slices[k].stop) for k in slots])

    def object_dims(self, obj: SceneObject) -> np.ndarray:
        """The observation dimensions that read a scene object."""
        return self.slices[obj.slot].start + np.asarray(obj.dims, dtype=np.int64)

    def min_obs_std(self) -> np.ndarray:
        """The normaliser's least std per observation dimension (`obs_std_floor`, else MIN_STD)."""
        floor = dict(self.obs_std_floor)
        return np.concatenate([np.full(dim, floor.get(key, MIN_STD), np.float64) for key, dim in self.obs_keys])

    @property
    def widens_limits(self) -> bool:
        """Whether any slot's observation limits keep a least margin (a kind's or its own)."""
        return bool(self.obs_kinds or self.obs_least_margin)

    def slot_kinds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per observation dimension: (least margin: its kind's or its slot's own, the larger; physical low, high)."""
        kinds, own = dict(self.obs_kinds), dict(self.obs_least_margin)
        rows = [
            (SLOT_KINDS.get(kinds.get(key, ""), SlotKind()), own.get(key, 0.0))
            for key, dim in self.obs_keys
            for _ in range(dim)
        ]
        least = np.array([max(kind.least_margin, margin) for kind, margin in rows], np.float64)
        return least, np.array([k.low for k, _ in rows], np.float64), np.array([k.high for k, _ in rows], np.float64)

    def difference_matrix(self, pairs: list[str]) -> np.ndarray:
        """[F, obs_dim] of 0 and +-1: for each "PLUS-MINUS" pair of equally sized slots, the rows that give
        observation[PLUS] - observation[MINUS] (an object's position relative to the hand, say)."""
        slices, rows = self.slices, []
        for pair in pairs:
            plus, sep, minus = pair.partition("-")
            if not sep or "-" in minus or plus not in slices or minus not in slices:
                raise ValueError(
                    f"observation difference {pair!r}: give PLUS-MINUS, two slots of {self.key} ({', '.join(slices)})"
                )
            a, b = slices[plus], slices[minus]
            if a.stop - a.start != b.stop - b.start:
                raise ValueError(f"observation difference {pair!r}: the slots have {a.stop - a.start} and "
                                 f"{b.stop - b.start} values")  # fmt: skip
            for i in range(a.stop - a.start):
                row = np.zeros(self.obs_dim, np.float32)
                row[a.start + i], row[b.start + i] = 1.0, -1.0
                rows.append(row)
        return np.stack(rows) if rows else np.zeros((0, self.obs_dim), np.float32)

    def slot_of(self) -> list[str]:
        """The slot of each observation dimension."""
        return [key for key, dim in self.obs_keys for _ in range(dim)]

    @property
    def obs_names(self) -> list[str]:
        return dimension_names(self.obs_keys)

    def to_spec(self) -> dict:
        return {
            "embodiment": self.key,
            "obs_keys": self.spec_obs_keys(),
            "obs_names": self.obs_names,
            "act_names": list(self.act_names),
            "channels": self.channels(),
            "hold_action": list(self.hold_action),
            "obs_kinds": dict(self.obs_kinds),
            **({"action_model": self.action_model.to_dict()} if self.action_model else {}),
        }

    def spec_obs_keys(self) -> list[dict[str, Any]]:
        """The spec's `obs_keys`: each slot's key and dim, its `source_key` where a file names it otherwise, and its
        `frame` (and `previous`) where it has one: what the server's demonstration generation reads."""
        sources, frames = dict(self.obs_source_keys), dict(self.obs_frames)
        out = []
        for key, dim in self.obs_keys:
            slot: dict[str, Any] = {"key": key, "dim": dim}
            slot |= {"source_key": sources[key]} if key in sources else {}
            slot |= {"frame": frames[key]} if key in frames else {}
            slot |= {"previous": True} if key in self.obs_previous else {}
            out.append(slot)
        return out

    def channels(self) -> dict[str, Any]:
        """The spec's `channels`: motion and gripper channel indices, each channel's kind, and the observation
        dimension that reads each absolute channel (None elsewhere)."""
        return {
            "motion": list(self.motion_channels),
            "gripper": list(self.gripper_channels),
            "kinds": list(self.action_kinds),
            "readings": list(self.action_readings),
        }

    @property
    def declares_action_kinds(self) -> bool:
        """Whether any channel is more than the plain-name default (velocity, or gripper where listed)."""
        plain = plain_kinds(len(self.act_names), self.gripper_channels)
        return self.action_kinds != plain or any(lim is not None for lim in self.action_limits)

    def action_entries(self) -> list[Any]:
        """The file's `actions`: plain names where a channel is the default, else objects with its kind."""
        if not self.declares_action_kinds:
            return list(self.act_names)
        names = self.obs_names
        out = []
        for name, kind, reading, limits in zip(self.act_names, self.action_kinds, self.action_readings,
                                               self.action_limits, strict=True):  # fmt: skip
            entry: dict[str, Any] = {"name": name, "kind": kind}
            if reading is not None:
                entry["reading"] = names[reading]
            if limits is not None:
                entry["low"], entry["high"] = limits
            out.append(entry)
        return out

    def to_file_dict(self) -> dict[str, Any]:
        """The embodiment file's content (`dmil-embodiment/1`)."""
        floor, kinds, margins = dict(self.obs_std_floor), dict(self.obs_kinds), dict(self.obs_least_margin)
        sources, frames = dict(self.obs_source_keys), dict(self.obs_frames)
        slots = []
        for key, dim in self.obs_keys:
            slot: dict[str, Any] = {"key": key, "dim": dim}
            extras = (("kind", kinds), ("least_std", floor), ("least_margin", margins), ("source_key", sources))
            slot |= {field: values[key] for field, values in (*extras, ("frame", frames)) if key in values}
            slot |= {"previous": True} if key in self.obs_previous else {}
            objects = [o.to_dict() for o in self.scene_objects if o.slot == key]
            slot |= {"objects": objects} if objects else {}
            slots.append(slot)
        out = {"format": FILE_FORMAT, "name": self.name, "version": self.version, "about": self.about}
        return out | {
            "observation": slots,
            "actions": self.action_entries(),
            "gripper_channels": list(self.gripper_channels),
            "hold_action": self.file_hold_action(),
            **({"action_model": self.action_model.to_dict()} if self.action_model else {}),
        }

    def file_hold_action(self) -> list[float | None]:
        """The file's `hold_action`: null on an absolute channel (it holds at its reading, not at a value)."""
        return [None if k == "absolute" else v for k, v in zip(self.action_kinds, self.hold_action, strict=True)]

    def to_file(self, path: str | Path) -> Path:
        """Write the embodiment file, one observation slot per line."""
        data = self.to_file_dict()
        slots = ",\n".join(f"    {json.dumps(slot)}" for slot in data.pop("observation"))
        head = json.dumps({k: data[k] for k in ("format", "name", "version", "about")}, indent=2)[:-2]
        actions = data.pop("actions")
        listed = json.dumps(actions) if all(isinstance(a, str) for a in actions) else (
            "[\n" + ",\n".join(f"    {json.dumps(a)}" for a in actions) + "\n  ]")  # fmt: skip
        tail = f',\n  "actions": {listed}'
        rest = [k for k in data if k not in ("format", "name", "version", "about")]  # the hold, the action model
        tail += "".join(f',\n  "{k}": {json.dumps(data[k])}' for k in rest)
        path = Path(path)
        path.write_text(f'{head},\n  "observation": [\n{slots}\n  ]{tail}\n}}\n')
        return path




def generic(
    obs_dim: int,
    act_dim: int,
    gripper_channels: tuple[int, ...] = (),
    action_kinds: tuple[str, ...] = (),
    action_readings: tuple[int | None, ...] = (),
) -> Embodiment:
    """A user's robot without a registered embodiment: flat observation, numbered action channels (of the kinds an
    import recorded; else velocity, gripper on `gripper_channels`)."""
    if action_kinds:
        gripper_channels = tuple(c for c, kind in enumerate(action_kinds) if kind == "gripper")
    return Embodiment(
        name="generic",
        obs_keys=(("state", obs_dim),),
        act_names=tuple(f"a{i}" for i in range(act_dim)),
        motion_channels=tuple(i for i in range(act_dim) if i not in gripper_channels),
        gripper_channels=gripper_channels,
        hold_action=(0.0,) * act_dim,
        action_kinds=action_kinds,
        action_readings=action_readings,
    )
