"""What a bundle's spec says about the robot: observation layout, action channels, and the hold action.

An embodiment is data: a JSON file (`dmil-embodiment/1`, docs/embodiments.md) that names the robot and its version,
its observation slots in order (key, size, and optionally a kind, a least std and a least margin), its action
channels, which of them are grippers, and its hold action. This package's own robots are such files (`builtin/`);
a user's robot is a file of its own, given to `dmil train`, `dmil export` and `dmil-server` by path, and needs no
code change.

An embodiment has a version (`key`: "panda-robosuite/4"): its observation layout changes only with a new version.
A bundle records the key it was trained for; `check_spec` refuses one whose key or layout disagrees with the
registered embodiment of that name (a name without a version is version 1, as bundles wrote it before).

`hold_action` is what a robot does with no fresh action (server late, stopped or gone): zero on the motion
channels, and on each gripper channel the last gripper command kept (a zero there could open the hand and drop
what it holds). `hold_action` below is the value before any command was sent.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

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

    def __post_init__(self) -> None:
        slots = {key for key, _ in self.obs_keys}
        named = (("obs_std_floor", self.obs_std_floor), ("obs_kinds", self.obs_kinds))
        for what, pairs in (*named, ("obs_least_margin", self.obs_least_margin)):
            unknown = sorted({key for key, _ in pairs} - slots)
            if unknown:
                raise ValueError(f"embodiment {self.name}: {what} names slots it does not have: {unknown}")
        bad = sorted({kind for _, kind in self.obs_kinds} - set(SLOT_KINDS))
        if bad:
            raise ValueError(f"embodiment {self.name}: unknown slot kinds {bad}; known: {sorted(SLOT_KINDS)}")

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
        return [f"{key}[{i}]" if dim > 1 else key for key, dim in self.obs_keys for i in range(dim)]

    def to_spec(self) -> dict:
        return {
            "embodiment": self.key,
            "obs_keys": [{"key": k, "dim": n} for k, n in self.obs_keys],
            "obs_names": self.obs_names,
            "act_names": list(self.act_names),
            "channels": {"motion": list(self.motion_channels), "gripper": list(self.gripper_channels)},
            "hold_action": list(self.hold_action),
            "obs_kinds": dict(self.obs_kinds),
        }

    def to_file_dict(self) -> dict[str, Any]:
        """The embodiment file's content (`dmil-embodiment/1`)."""
        floor, kinds, margins = dict(self.obs_std_floor), dict(self.obs_kinds), dict(self.obs_least_margin)
        slots = []
        for key, dim in self.obs_keys:
            slot: dict[str, Any] = {"key": key, "dim": dim}
            extras = (("kind", kinds), ("least_std", floor), ("least_margin", margins))
            slot |= {field: values[key] for field, values in extras if key in values}
            slots.append(slot)
        out = {"format": FILE_FORMAT, "name": self.name, "version": self.version, "about": self.about}
        return out | {
            "observation": slots,
            "actions": list(self.act_names),
            "gripper_channels": list(self.gripper_channels),
            "hold_action": list(self.hold_action),
        }

    def to_file(self, path: str | Path) -> Path:
        """Write the embodiment file, one observation slot per line."""
        data = self.to_file_dict()
        slots = ",\n".join(f"    {json.dumps(slot)}" for slot in data.pop("observation"))
        head = json.dumps({k: data[k] for k in ("format", "name", "version", "about")}, indent=2)[:-2]
        tail = "".join(f',\n  "{k}": {json.dumps(data[k])}' for k in ("actions", "gripper_channels", "hold_action"))
        path = Path(path)
        path.write_text(f'{head},\n  "observation": [\n{slots}\n  ]{tail}\n}}\n')
        return path


FILE_FORMAT = "dmil-embodiment/1"
NAME = re.compile(r"[a-z0-9][a-z0-9._-]{0,63}", re.ASCII)
SLOT_FIELDS = {"key", "dim", "kind", "least_std", "least_margin", "about"}
FILE_FIELDS = {"format", "name", "version", "about", "observation", "actions", "gripper_channels", "hold_action"}


class EmbodimentFileError(ValueError):
    """An embodiment file that cannot be read; the message names the file and the field."""


def embodiment_from_dict(data: Any, where: str = "the embodiment") -> Embodiment:
    """An embodiment from a file's content, every field checked (EmbodimentFileError names the one that is wrong)."""

    def fail(message: str) -> EmbodimentFileError:
        return EmbodimentFileError(f"{where}: {message} (the format: docs/embodiments.md)")

    if not isinstance(data, dict):
        raise fail("must be a JSON object")
    if data.get("format") != FILE_FORMAT:
        raise fail(f"'format' must be {FILE_FORMAT!r}, not {data.get('format')!r}")
    unknown = sorted(set(data) - FILE_FIELDS)
    if unknown:
        raise fail(f"unknown field(s) {unknown}; the fields are {sorted(FILE_FIELDS)}")
    name, version = data.get("name"), data.get("version", 1)
    if not isinstance(name, str) or not NAME.fullmatch(name):
        raise fail(f"'name' must be lower-case letters, digits, '.', '_' or '-' (at most 64), not {name!r}")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise fail(f"'version' must be a whole number from 1, not {version!r}")
    slots = data.get("observation")
    if not isinstance(slots, list) or not slots:
        raise fail('\'observation\' must be a non-empty list of slots {"key": ..., "dim": ...} in order')
    obs_keys, extras = [], {"kind": [], "least_std": [], "least_margin": []}
    for i, slot in enumerate(slots):
        key, dim = _slot(slot, i, fail)
        if key in dict(obs_keys):
            raise fail(f"observation slot {key!r} appears twice")
        obs_keys.append((key, dim))
        for field in extras:
            if field in slot:
                extras[field].append((key, _slot_extra(slot[field], field, key, fail)))
    acts = data.get("actions")
    if not isinstance(acts, list) or not acts or not all(isinstance(a, str) and a for a in acts):
        raise fail("'actions' must be a non-empty list of channel names")
    if len(set(acts)) != len(acts):
        raise fail("'actions' names a channel twice")
    grippers = data.get("gripper_channels", [])
    if not isinstance(grippers, list) or not all(type(c) is int and 0 <= c < len(acts) for c in grippers):
        raise fail(f"'gripper_channels' must list action channel indices in [0, {len(acts) - 1}]")
    hold = data.get("hold_action")
    if (
        not isinstance(hold, list)
        or len(hold) != len(acts)
        or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in hold)
    ):
        raise fail(f"'hold_action' must be {len(acts)} finite numbers, one per action channel")
    about = data.get("about", "")
    if not isinstance(about, str):
        raise fail("'about' must be text")
    return Embodiment(
        name=name,
        obs_keys=tuple(obs_keys),
        act_names=tuple(acts),
        motion_channels=tuple(c for c in range(len(acts)) if c not in grippers),
        gripper_channels=tuple(sorted(set(grippers))),
        hold_action=tuple(float(v) for v in hold),
        version=version,
        obs_std_floor=tuple(extras["least_std"]),
        obs_kinds=tuple(extras["kind"]),
        obs_least_margin=tuple(extras["least_margin"]),
        about=about,
    )


def _slot(slot: Any, i: int, fail) -> tuple[str, int]:
    if not isinstance(slot, dict):
        raise fail(f'observation slot {i} must be an object {{"key": ..., "dim": ...}}')
    unknown = sorted(set(slot) - SLOT_FIELDS)
    if unknown:
        raise fail(f"observation slot {i}: unknown field(s) {unknown}; a slot's fields are {sorted(SLOT_FIELDS)}")
    key, dim = slot.get("key"), slot.get("dim")
    if not isinstance(key, str) or not key or not key.isprintable():
        raise fail(f"observation slot {i}: 'key' must be a non-empty name")
    if type(dim) is not int or dim < 1:
        raise fail(f"observation slot {key!r}: 'dim' must be a whole number from 1, not {dim!r}")
    return key, dim


def _slot_extra(value: Any, field: str, key: str, fail) -> Any:
    if field == "kind":
        if value not in SLOT_KINDS:
            raise fail(f"observation slot {key!r}: 'kind' must be one of {sorted(SLOT_KINDS)}, not {value!r}")
        return value
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
        raise fail(f"observation slot {key!r}: {field!r} must be a number")
    if value < 0 or (field == "least_std" and value == 0):
        raise fail(f"observation slot {key!r}: {field!r} must be {'above' if field == 'least_std' else 'at least'} 0")
    return float(value)


def load_embodiment(path: str | Path) -> Embodiment:
    """An embodiment file (EmbodimentFileError: unreadable, not JSON, or a field that is wrong)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as err:
        raise EmbodimentFileError(f"{path}: no such embodiment file") from err
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise EmbodimentFileError(f"{path}: not a readable JSON embodiment file ({err})") from err
    return embodiment_from_dict(data, str(path))


BUILTIN = Path(__file__).resolve().parent / "builtin"
# The registry: this package's embodiments (one file each in builtin/), and any a process registers from a user's
# file (`register`). Which simulator has which: envs/registry.py.
EMBODIMENTS = {e.name: e for e in map(load_embodiment, sorted(BUILTIN.glob("*.json")))}
SAWYER_METAWORLD = EMBODIMENTS["sawyer-metaworld"]
PANDA_ROBOSUITE = EMBODIMENTS["panda-robosuite"]
FRANKA_KITCHEN = EMBODIMENTS["franka-kitchen"]
POINT_MASS = EMBODIMENTS["point-mass-synthetic"]


def register(emb: Embodiment) -> Embodiment:
    """Add a user's embodiment to this process's registry, so bundles naming it are checked against it. A name
    registered already must come with the same definition."""
    known = EMBODIMENTS.get(emb.name)
    if known is not None and known != emb:
        what = "a built-in embodiment" if (BUILTIN / f"{emb.name}.json").is_file() else "registered already"
        raise EmbodimentFileError(f"embodiment {emb.name!r} is {what}, with another definition; give yours a new name")
    EMBODIMENTS[emb.name] = emb
    return emb


def resolve_embodiment(ref: str, base: str | Path | None = None) -> Embodiment:
    """An embodiment named by `ref`: the path of an embodiment file (relative to `base`, if given and the path is
    relative), or the key or name of a registered one ("panda-robosuite/4", "panda-robosuite")."""
    path = Path(ref)
    if base is not None and not path.is_absolute():
        path = Path(base) / path
    if ref.endswith(".json") or path.is_file():
        return load_embodiment(path)
    name, version = parse_key(ref)
    emb = EMBODIMENTS.get(name)
    if emb is None:
        known = ", ".join(sorted(e.key for e in EMBODIMENTS.values()))
        raise EmbodimentFileError(
            f"embodiment {ref!r} is neither an embodiment file nor a known embodiment ({known}); describe your robot "
            "in a file (docs/embodiments.md) and give its path"
        )
    if "/" in ref and version != emb.version:
        raise EmbodimentFileError(f"embodiment {ref!r}: this package's {name} is {emb.key}")
    return emb


def recorded_embodiment(extra: dict[str, Any]) -> Embodiment | None:
    """The embodiment a checkpoint's provenance records: its definition (written since embodiments are files), else
    a registered embodiment of the recorded key; None when it records none."""
    if extra.get("embodiment_definition"):
        return embodiment_from_dict(extra["embodiment_definition"], "the checkpoint's embodiment")
    key = extra.get("embodiment")
    if not key:
        return None
    name, version = parse_key(key)
    emb = EMBODIMENTS.get(name)
    if emb is None or emb.version != version:
        raise EmbodimentFileError(
            f"the data was collected for embodiment {key!r}, which this process does not know: give its file "
            "(--embodiment FILE)"
        )
    return emb


class EmbodimentMismatch(ValueError):
    """Observations laid out for one embodiment version offered to a model or robot expecting another."""


def parse_key(key: str) -> tuple[str, int]:
    """ "panda-robosuite/4" -> ("panda-robosuite", 4); a name without a version is version 1."""
    name, _, version = str(key).partition("/")
    if version and not version.isdigit():
        raise EmbodimentMismatch(f"embodiment {key!r}: the version after '/' must be a number")
    return name, int(version or 1)


def _layout(obs_keys) -> list[tuple[str, int]]:
    return [(k["key"], int(k["dim"])) if isinstance(k, dict) else (k[0], int(k[1])) for k in obs_keys]


def check_spec(spec: dict, ours: Embodiment | None = None) -> None:
    """A spec naming a registered embodiment (or `ours`) must name its current version and carry its layout
    (EmbodimentMismatch names both). Specs of robots this process has no file of (generic, a user's own that no
    `register` call added) are not checked."""
    name, version = parse_key(spec.get("embodiment", "generic"))
    if ours is not None and ours.name != name:
        raise EmbodimentMismatch(f"the bundle is for {name}/{version}, not for {ours.key}")
    ours = ours or EMBODIMENTS.get(name)
    if ours is None:
        return
    theirs = _layout(spec.get("obs_keys") or [])
    if version != ours.version:
        raise EmbodimentMismatch(
            f"made for {name}/{version} ({sum(d for _, d in theirs)}-d observation), but this package's {name} is "
            f"{ours.key} ({ours.obs_dim}-d: {', '.join(k for k, _ in ours.obs_keys)}): the observations differ; "
            f"train on demonstrations collected for {ours.key}"
        )
    if theirs != list(ours.obs_keys):
        pairs = enumerate(zip(theirs, ours.obs_keys, strict=False))
        diff = next((i for i, (a, b) in pairs if a != b), min(len(theirs), len(ours.obs_keys)))
        raise EmbodimentMismatch(
            f"names {ours.key} but its obs_keys disagree with that version's from slot {diff} "
            f"({theirs[diff : diff + 2]} against {list(ours.obs_keys[diff : diff + 2])})"
        )


def check_robot(spec: dict, expected: str) -> None:
    """The robot produces observations for embodiment `expected` (name/version): refuse a spec naming another."""
    served, produced = parse_key(spec.get("embodiment", "generic")), parse_key(expected)
    if served != produced:
        raise EmbodimentMismatch(
            f"the server's model is for {served[0]}/{served[1]}, but this robot produces {produced[0]}/{produced[1]} "
            "observations"
        )


def generic(obs_dim: int, act_dim: int, gripper_channels: tuple[int, ...] = ()) -> Embodiment:
    """A user's robot without a registered embodiment: flat observation, numbered action channels."""
    return Embodiment(
        name="generic",
        obs_keys=(("state", obs_dim),),
        act_names=tuple(f"a{i}" for i in range(act_dim)),
        motion_channels=tuple(i for i in range(act_dim) if i not in gripper_channels),
        gripper_channels=gripper_channels,
        hold_action=(0.0,) * act_dim,
    )
