"""The robot protocol, version 1 (docs/protocol.md): key space, encodings, attachments, error replies, the Zenoh
session config and the hold-action rule. The one module that the server and the robots both import, so they
cannot drift apart. Needs numpy, and eclipse-zenoh for `zenoh_config`; never torch.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

PROTOCOL = 1
PREFIX = "dmil/@v1"  # the verbatim chunk @v1 pins the protocol version
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def act_key(robot_id: str) -> str:
    return f"{PREFIX}/robots/{robot_id}/act"


def spec_key(robot_id: str) -> str:
    return f"{PREFIX}/robots/{robot_id}/spec"


def server_key(server_id: str) -> str:
    return f"{PREFIX}/servers/{server_id}"


# -------------------------------------------------------------------------------------------------- payloads


def encode_floats(values) -> bytes:
    """An observation (query) or an action (reply): raw little-endian float32."""
    return np.ascontiguousarray(values, dtype="<f4").tobytes()


def decode_floats(raw: bytes, count: int) -> np.ndarray | None:
    """`count` little-endian float32, or None when the payload is not exactly that long."""
    if len(raw) != 4 * count:
        return None
    return np.frombuffer(raw, dtype="<f4")


def query_attachment(seq: int) -> bytes:
    return json.dumps({"seq": seq}).encode()


def reply_attachment(seq: Any, version: int, skill: int, compute_us: float, stopped: bool) -> bytes:
    return json.dumps(
        {"seq": seq, "version": version, "skill": skill, "compute_us": compute_us, "stopped": stopped}
    ).encode()


def error_payload(code: str, detail: str) -> bytes:
    """A `reply_err` payload: UTF-8 JSON {"error": code, "detail": text}."""
    return json.dumps({"error": code, "detail": detail}).encode()


def error_reason(payload: bytes) -> str:
    """What a robot counts for an error reply: `error:<code>` for the server's JSON errors, `timeout` for Zenoh's
    own plain-text reply to a query that ran out of time, `error:transport` for anything else."""
    try:
        return f"error:{json.loads(payload).get('error')}"
    except (ValueError, AttributeError):
        return "timeout" if b"timeout" in payload.lower() else "error:transport"


# -------------------------------------------------------------------------------------------------- behaviour


def hold_action(spec: dict, last_action: np.ndarray | None) -> np.ndarray:
    """What a robot does with no fresh action: zero motion; each gripper channel keeps the last command sent
    (the spec's `hold_action` value before any), since a zero there could open the hand."""
    hold = np.asarray(spec["hold_action"], dtype=np.float32).copy()
    grippers = spec["channels"]["gripper"]
    if last_action is not None and grippers:
        hold[grippers] = np.asarray(last_action, dtype=np.float32)[grippers]
    return hold


def zenoh_config(
    mode: str = "peer",
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    config_file: str | None = None,
):
    """A Zenoh config from a file (TLS, authentication, ...) or from the mode and endpoints. Multicast
    scouting is off: peers are found through the given endpoints only."""
    import zenoh

    cfg = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if not config_file:
        cfg.insert_json5("mode", json.dumps(mode))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        if listen:
            cfg.insert_json5("listen/endpoints", json.dumps(listen))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(connect))
    return cfg
