"""A robot's `robot.json`, read and checked field by field: what the registry restores a robot from."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any


class StateError(ValueError):
    """A robot's persisted state that cannot be served; the message says why."""


def read_robot_json(path: Path, robot_id: str) -> dict[str, Any]:
    """robot.json, checked field by field (raises StateError)."""
    if not path.is_file():
        raise StateError("robot.json is missing")
    try:
        meta = json.loads(path.read_bytes())
    except (ValueError, UnicodeDecodeError, RecursionError) as err:
        raise StateError(f"robot.json is not valid JSON ({err})") from err
    if not isinstance(meta, dict):
        raise StateError("robot.json is not a JSON object")
    if meta.get("robot_id") != robot_id:
        raise StateError(f"robot.json names robot {meta.get('robot_id')!r:.80} but lies in robots/{robot_id}")
    if not isinstance(meta.get("model"), str):
        raise StateError("robot.json has no model name")
    version, history = meta.get("version"), meta.get("history")
    if not isinstance(version, int) or isinstance(version, bool) or version < 0:
        raise StateError(f"robot.json: version must be an integer >= 0 (got {version!r:.40})")
    if not isinstance(meta.get("stopped"), bool):
        raise StateError("robot.json: stopped must be true or false")
    if not isinstance(history, list) or not all(
        isinstance(h, dict) and isinstance(h.get("version"), int) and h["version"] >= 1 for h in history
    ):
        raise StateError("robot.json: history must be a list of {version >= 1, ...}")
    if version != 0 and version not in {h["version"] for h in history}:
        raise StateError(f"robot.json: version {version} is not in its history")
    if "bundle" in meta and not (isinstance(meta["bundle"], str) and re.fullmatch(r"[0-9a-f]{64}", meta["bundle"])):
        raise StateError("robot.json: bundle must be the 64 hex digits of its bundle's hash")
    key = meta.get("reply_key")
    if key is not None and not (isinstance(key, str) and re.fullmatch(r"[0-9a-f]{64}", key)):
        raise StateError("robot.json: reply_key must be 64 lowercase hex digits")
    return meta


def read_json_quietly(path: Path) -> dict:
    try:
        meta = json.loads(path.read_bytes())
    except (OSError, ValueError, UnicodeDecodeError, RecursionError):
        return {}
    return meta if isinstance(meta, dict) else {}
