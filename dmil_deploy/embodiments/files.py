"""Reading and checking embodiment files (`dmil-embodiment/1`, docs/embodiments.md)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

from dmil_deploy.embodiments.embodiment import ACTION_KINDS, FILE_FORMAT, SLOT_KINDS, Embodiment, dimension_names
from dmil_deploy.embodiments.frames import action_model_from, frame_parts
from dmil_deploy.embodiments.objects import objects_from

NAME = re.compile(r"[a-z0-9][a-z0-9._-]{0,63}", re.ASCII)
SLOT_FIELDS = {
    "key", "dim", "kind", "least_std", "least_margin", "source_key", "frame", "previous", "objects", "about",
}  # fmt: skip
ACTION_FIELDS = {"name", "kind", "reading", "low", "high", "about"}
FILE_FIELDS = {
    "format", "name", "version", "about", "observation", "actions", "gripper_channels", "hold_action", "action_model",
}  # fmt: skip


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
    obs_keys, extras = [], {"kind": [], "least_std": [], "least_margin": [], "source_key": [], "frame": []}
    previous, objects = [], []
    for i, slot in enumerate(slots):
        key, dim = _slot(slot, i, fail)
        if key in dict(obs_keys):
            raise fail(f"observation slot {key!r} appears twice")
        obs_keys.append((key, dim))
        for field in extras:
            if field in slot:
                extras[field].append((key, _slot_extra(slot[field], field, key, fail)))
        if _previous(slot, key, fail):
            previous.append(key)
        if "objects" in slot:
            objects.extend(objects_from(slot["objects"], key, dim, fail))
    actions = _actions(data, obs_keys, fail)
    model = data.get("action_model")
    if model is not None:
        model = action_model_from(model, len(actions["act_names"]), fail)
    about = data.get("about", "")
    if not isinstance(about, str):
        raise fail("'about' must be text")
    try:
        return _embodiment(name, version, about, obs_keys, extras, actions, previous, model, objects)
    except ValueError as err:  # what the record itself checks (frames that generation could not use)
        raise fail(str(err).removeprefix(f"embodiment {name}: ")) from None


def _embodiment(name, version, about, obs_keys, extras, actions, previous, model, objects) -> Embodiment:
    return Embodiment(
        name=name,
        obs_keys=tuple(obs_keys),
        **actions,
        version=version,
        obs_std_floor=tuple(extras["least_std"]),
        obs_kinds=tuple(extras["kind"]),
        obs_least_margin=tuple(extras["least_margin"]),
        obs_source_keys=tuple(extras["source_key"]),
        about=about,
        obs_frames=tuple(extras["frame"]),
        obs_previous=tuple(previous),
        action_model=model,
        scene_objects=tuple(objects),
    )


def _known_fields(entry: dict, known: set[str], where: str, whose: str, fail) -> None:
    unknown = sorted(set(entry) - known)
    if unknown:
        raise fail(f"{where}: unknown field(s) {unknown}; {whose} fields are {sorted(known)}")


def _slot(slot: Any, i: int, fail) -> tuple[str, int]:
    if not isinstance(slot, dict):
        raise fail(f'observation slot {i} must be an object {{"key": ..., "dim": ...}}')
    _known_fields(slot, SLOT_FIELDS, f"observation slot {i}", "a slot's", fail)
    key, dim = slot.get("key"), slot.get("dim")
    if not isinstance(key, str) or not key or not key.isprintable():
        raise fail(f"observation slot {i}: 'key' must be a non-empty name")
    if type(dim) is not int or dim < 1:
        raise fail(f"observation slot {key!r}: 'dim' must be a whole number from 1, not {dim!r}")
    return key, dim


def _previous(slot: dict, key: str, fail) -> bool:
    """A slot's `previous` flag: it holds its frame's value at the step before (true), else absent or false."""
    value = slot.get("previous", False)
    if not isinstance(value, bool):
        raise fail(f"observation slot {key!r}: 'previous' must be true or false")
    if value and "frame" not in slot:
        raise fail(f"observation slot {key!r}: 'previous' needs the slot's 'frame' (the frame it held a step before)")
    return value


def _slot_extra(value: Any, field: str, key: str, fail) -> Any:
    if field == "frame":
        try:
            frame_parts(value if isinstance(value, str) else "")
        except ValueError as err:
            raise fail(f"observation slot {key!r}: {err}") from None
        return value
    if field == "source_key":
        if not isinstance(value, str) or not value or not value.isprintable():
            raise fail(f"observation slot {key!r}: 'source_key' must be a non-empty name (a file's obs/<name>)")
        return value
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




def _actions(data: dict, obs_keys: list[tuple[str, int]], fail) -> dict[str, Any]:
    """The action channels: each a plain name (kind: gripper where `gripper_channels` lists it, velocity elsewhere)
    or an object {"name", "kind", "reading" (absolute channels), "low"/"high" (physical limits)}; and the hold."""
    acts = data.get("actions")
    if not isinstance(acts, list) or not acts:
        raise fail("'actions' must be a non-empty list of channel names or channel objects")
    listed = data.get("gripper_channels")
    if listed is not None and (
        not isinstance(listed, list) or not all(type(c) is int and 0 <= c < len(acts) for c in listed)
    ):
        raise fail(f"'gripper_channels' must list action channel indices in [0, {len(acts) - 1}]")
    dims = {name: i for i, name in enumerate(dimension_names(obs_keys))}
    channels = [_channel(a, c, c in (listed or []), dims, fail) for c, a in enumerate(acts)]
    names = [ch[0] for ch in channels]
    if len(set(names)) != len(names):
        raise fail("'actions' names a channel twice")
    kinds = tuple(ch[1] for ch in channels)
    grippers = tuple(c for c, kind in enumerate(kinds) if kind == "gripper")
    if listed is not None and tuple(sorted(set(listed))) != grippers:
        raise fail(f"'gripper_channels' {listed} disagrees with the channels of kind gripper {list(grippers)}")
    return {
        "act_names": tuple(names),
        "motion_channels": tuple(c for c in range(len(acts)) if c not in grippers),
        "gripper_channels": grippers,
        "hold_action": _hold(data.get("hold_action"), kinds, fail),
        "action_kinds": kinds,
        "action_readings": tuple(ch[2] for ch in channels),
        "action_limits": tuple(ch[3] for ch in channels),
    }


def _channel(entry: Any, c: int, listed_gripper: bool, dims: dict[str, int], fail):
    if isinstance(entry, str) and entry:
        return entry, "gripper" if listed_gripper else "velocity", None, None
    if not isinstance(entry, dict):
        raise fail(f"action channel {c} must be a name or an object {{\"name\": ..., \"kind\": ...}}")
    _known_fields(entry, ACTION_FIELDS, f"action channel {c}", "a channel's", fail)
    name, kind = entry.get("name"), entry.get("kind")
    if not isinstance(name, str) or not name:
        raise fail(f"action channel {c}: 'name' must be a non-empty name")
    if kind not in ACTION_KINDS:
        raise fail(f"action channel {name!r}: 'kind' must be one of {list(ACTION_KINDS)}, not {kind!r}")
    reading = entry.get("reading")
    if kind == "absolute" and reading not in dims:
        raise fail(f"action channel {name!r} is absolute: 'reading' must name the observation dimension that reads "
                   f"its joint (one of {list(dims)[:6]}...), not {reading!r}: the robot holds there before any "
                   "action arrived")  # fmt: skip
    if kind != "absolute" and reading is not None:
        raise fail(f"action channel {name!r}: only an absolute channel has a 'reading'")
    return name, kind, dims.get(reading), _limits(entry, name, fail)


def _limits(entry: dict, name: str, fail) -> tuple[float, float] | None:
    if "low" not in entry and "high" not in entry:
        return None
    low, high = entry.get("low"), entry.get("high")
    if not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in (low, high)):
        raise fail(f"action channel {name!r}: 'low' and 'high' must both be finite numbers")
    if not low < high:
        raise fail(f"action channel {name!r}: 'low' ({low}) must be below 'high' ({high})")
    return float(low), float(high)


def _hold(hold: Any, kinds: tuple[str, ...], fail) -> tuple[float, ...]:
    """The hold before any action: a finite number per channel, null on an absolute channel (it holds at its
    reading); an absolute channel's value is 0.0 in the record, never used."""
    n = len(kinds)
    wrong = f"'hold_action' must be {n} finite numbers, one per action channel (null on an absolute channel)"
    if not isinstance(hold, list) or len(hold) != n:
        raise fail(wrong)
    out = []
    for c, (value, kind) in enumerate(zip(hold, kinds, strict=True)):
        if kind == "absolute":
            if value is not None:
                raise fail(f"'hold_action'[{c}]: an absolute channel holds at its reading; write null there")
            out.append(0.0)
        elif isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
            out.append(float(value))
        else:
            raise fail(f"{wrong}; channel {c} is {value!r}")
    return tuple(out)
