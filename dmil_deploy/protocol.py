"""The robot protocol, version 1 (docs/protocol.md): key space, encodings, attachments, error replies, the Zenoh
session config and the hold-action rule. The one module that the server and the robots both import, so they
cannot drift apart. Needs numpy, and eclipse-zenoh for `zenoh_config`; never torch.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import re
import secrets
import time
from typing import Any

import numpy as np

PROTOCOL = 1
PREFIX = "dmil/@v1"  # the verbatim chunk @v1 pins the protocol version
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def act_key(robot_id: str) -> str:
    return f"{PREFIX}/robots/{robot_id}/act"


def spec_key(robot_id: str) -> str:
    return f"{PREFIX}/robots/{robot_id}/spec"


_SERVERS, _OWNERS = f"{PREFIX}/servers", f"{PREFIX}/owners"


def server_key(server_id: str) -> str:
    """The liveliness token of a server that is up (`server_key("*")` selects them all)."""
    return f"{_SERVERS}/{server_id}"


def owner_key(robot_id: str, server_id: str) -> str:
    """The liveliness token of the server that owns (serves) a robot (`owner_key(robot, "*")`: its owners)."""
    return f"{_OWNERS}/{robot_id}/{server_id}"


def server_of(key: str) -> str | None:
    """The server id of a `server_key`, or None for another key."""
    head, _, server_id = str(key).rpartition("/")
    return server_id if head == _SERVERS and server_id else None


def owner_of(key: str) -> tuple[str, str] | None:
    """(robot id, server id) of an `owner_key`, or None for another key."""
    head, _, rest = str(key).partition(_OWNERS + "/")
    robot_id, _, server_id = rest.partition("/")
    return (robot_id, server_id) if not head and robot_id and server_id and "/" not in server_id else None


# -------------------------------------------------------------------------------------------------- payloads


def encode_floats(values) -> bytes:
    """An observation (query) or an action (reply): raw little-endian float32."""
    return np.ascontiguousarray(values, dtype="<f4").tobytes()


def decode_floats(raw: bytes, count: int) -> np.ndarray | None:
    """`count` little-endian float32, or None when the payload is not exactly that long."""
    if len(raw) != 4 * count:
        return None
    return np.frombuffer(raw, dtype="<f4")


def query_attachment(
    seq: int, nonce: str | None = None, mac: str | None = None, budget_us: float | None = None,
    episode: str | int | None = None,
) -> bytes:  # fmt: skip
    """{"seq"}; from a client that holds the robot's reply key, its session `nonce` and the query's `mac`; with a
    `budget_us` (how long the client waits for this reply), also `sent_us` (its clock, now) so that the server can
    drop the query unanswered once it has waited past the budget (`server.zenoh_io.Staleness`); with an `episode`
    mark, that (optional, not signed: a server's recorder closes an episode where the mark changes). The JSON that
    `json.dumps` writes, built directly because it is on every act query's path."""
    text = b'{"seq": ' + _dumps(seq)
    if nonce is not None:
        text += b', "nonce": ' + _dumps(nonce)
    if mac is not None:
        text += b', "mac": ' + _dumps(mac)
    if budget_us is not None:
        text += b', "budget_us": ' + _dumps(round(budget_us, 1)) + b', "sent_us": %d' % round(time.time() * 1e6)
    if episode is not None:
        text += b', "episode": ' + _dumps(episode)
    return text + b"}"


def _dumps(part: Any) -> bytes:
    """`json.dumps(part)` as bytes (NaN and infinities as it writes them), without its cost for the usual parts."""
    if type(part) is float:
        return repr(part).encode() if part - part == 0.0 else json.dumps(part).encode()
    if part is None or type(part) in (bool, int) or (type(part) is str and _PLAIN.fullmatch(part)):
        return _json_bytes(part)
    return json.dumps(part).encode()


def reply_attachment(
    seq: Any, version: int, skill: int, compute_us: float, stopped: bool, mac: str | None = None
) -> bytes:
    """{"seq", "version", "skill", "compute_us", "stopped"[, "mac"]}: the JSON that `json.dumps` writes, built
    directly because it is on every act reply's path (a third of json.dumps's cost)."""
    head = (
        b'{"seq": '
        + _json_bytes(seq)
        + b', "version": %d, "skill": %d, "compute_us": %s, "stopped": %s'
        % (version, skill, repr(float(compute_us)).encode(), _LITERALS[bool(stopped)])
    )
    return head + (b"}" if mac is None else b', "mac": "' + mac.encode("ascii") + b'"}')


# -------------------------------------------------------------------------------------------------- reply keys
# Each robot's server gives it a secret reply key (over the authenticated HTTP API only). The server signs every
# reply with it (HMAC-SHA256 over the robot, the client's nonce, seq, version, skill, stopped and the payload) and a
# client that holds it accepts only replies that verify; in the protected reads mode the server also requires
# each query to be signed. Every part is length-prefixed, so no two different messages sign the same bytes.


def new_reply_key() -> str:
    """A fresh per-robot reply key: 32 random bytes, hex."""
    return secrets.token_hex(32)


_LITERALS = {True: b"true", False: b"false", None: b"null"}
_PLAIN = re.compile(r"[A-Za-z0-9_.@/-]*")


def _json_bytes(part: Any) -> bytes:
    """`json.dumps(part)` as bytes, without its cost for the usual parts (ints, booleans, null)."""
    if part is None or part is True or part is False:
        return _LITERALS[part]
    if type(part) is int:
        return str(part).encode()
    if type(part) is str and _PLAIN.fullmatch(part):  # robot ids, nonces, kinds: nothing to escape
        return b'"' + part.encode() + b'"'
    return json.dumps(part, allow_nan=False).encode()


def _message(parts: tuple) -> bytes:
    """What is signed: each part (bytes as they are; anything else as its JSON text) after its length, 8 bytes
    big-endian. ValueError for a part that is not strict JSON (NaN)."""
    out = []
    for part in parts:
        data = part if isinstance(part, bytes) else _json_bytes(part)
        out += (len(data).to_bytes(8, "big"), data)
    return b"".join(out)


try:  # OpenSSL's HMAC object, the one hmac.HMAC wraps: copy, update and hexdigest without a Python frame each
    from _hashlib import hmac_new as _hmac_new
except ImportError:  # an interpreter without OpenSSL's hashlib: hmac.HMAC, the same signatures a little slower
    _hmac_new = None

_KEYS: dict[str | bytes, Any] = {}  # key -> its keyed HMAC-SHA256 (a server signs with a few keys, often)
_SIGNERS: dict[tuple, Signer] = {}  # (key, kind, robot, nonce) -> its Signer (bounded, as _KEYS)


def _keyed(key: str | bytes):
    """HMAC-SHA256 keyed once (hex or bytes), to copy: keying it per message would cost two more SHA-256 blocks."""
    keyed = _KEYS.get(key)
    if keyed is None:
        raw = bytes.fromhex(key) if isinstance(key, str) else bytes(key)
        if len(_KEYS) >= 4096:  # bounded: keys of deleted robots do not pile up
            _KEYS.clear()
        keyed = _KEYS[key] = (
            _hmac_new(raw, digestmod="sha256") if _hmac_new else hmac.new(raw, digestmod=hashlib.sha256)
        )
    return keyed


class Signer:
    """The signature of `kind`, the robot and the leading `parts` (a client's nonce), followed by what `mac`
    is given: `Signer(key, kind, robot, nonce).mac(seq, payload) == sign(key, kind, robot, nonce, seq, payload)`.
    What does not change between two messages of a client is encoded and hashed once, here: each query or reply
    then hashes only its own parts, in one copy of the keyed state (HMAC's update is incremental: the same bytes,
    the same signature). ValueError (from here or `mac`) for a part that is not strict JSON."""

    __slots__ = ("_state",)

    def __init__(self, key: str | bytes, kind: str, robot_id: str, *parts: Any) -> None:
        self._state = _keyed(key).copy()
        self._state.update(_message((kind, robot_id, *parts)))

    def mac(self, *parts: Any) -> str:
        state = self._state.copy()
        state.update(_message(parts))
        return state.hexdigest()

    def verify(self, mac: Any, *parts: Any) -> bool:
        """Whether `mac` (from an attachment: any JSON value) signs these parts, in constant time."""
        try:
            return isinstance(mac, str) and hmac.compare_digest(mac, self.mac(*parts))
        except ValueError:  # a part that is not strict JSON (NaN) cannot have been signed
            return False


def signer(key: str | bytes, kind: str, robot_id: str, nonce: Any) -> Signer:
    """The `Signer` of a client's messages of one kind (its nonce: any JSON value from an attachment), kept for the
    next (a server answers a few clients many times a second). ValueError for a nonce that is not strict JSON."""
    if type(nonce) is not str:  # a nonce of another type is an odd client's (or a forger's): not kept
        return Signer(key, kind, robot_id, nonce)
    at = (key, kind, robot_id, nonce)
    found = _SIGNERS.get(at)
    if found is None:
        if len(_SIGNERS) >= 4096:  # bounded: a flood of nonces costs a rebuild, never memory
            _SIGNERS.clear()
        found = _SIGNERS[at] = Signer(key, kind, robot_id, nonce)
    return found


def sign(key: str | bytes, kind: str, robot_id: str, *parts: Any) -> str:
    """HMAC-SHA256 (hex) of `kind`, the robot and `parts` (bytes as they are; anything else as its JSON text)."""
    if parts:  # the first part is the client's nonce in every message of the protocol
        return signer(key, kind, robot_id, parts[0]).mac(*parts[1:])
    return Signer(key, kind, robot_id).mac()


def verify(mac: Any, key: str | bytes, kind: str, robot_id: str, *parts: Any) -> bool:
    """Whether `mac` (from an attachment: any JSON value) is the signature of these parts, in constant time."""
    try:
        return isinstance(mac, str) and hmac.compare_digest(mac, sign(key, kind, robot_id, *parts))
    except ValueError:  # a part that is not strict JSON (NaN) cannot have been signed
        return False


def act_reply_mac(key, robot_id: str, nonce: Any, seq: Any, version: int, skill: int, stopped: bool, action: bytes):
    return sign(key, "act-reply", robot_id, nonce, seq, version, skill, stopped, action)


def spec_reply_mac(key, robot_id: str, nonce: Any, spec: bytes) -> str:
    return sign(key, "spec-reply", robot_id, nonce, spec)


def query_mac(key, kind: str, robot_id: str, nonce: Any, seq: Any, payload: bytes) -> str:
    """The signature of an `act` or `spec` query (kind "act-query" / "spec-query"; a spec query's payload is empty).
    The server checks it as `verify(mac, key, kind, robot_id, nonce, seq, payload)`."""
    return sign(key, kind, robot_id, nonce, seq, payload)


# An attachment holds a few short fields (seq, nonce, mac, budget_us, sent_us; a reply's version, skill, ...): a
# few hundred bytes, one level deep. The bounds are checked before JSON is parsed, so that no attachment can make the
# parser recurse past Python's limit (a RecursionError, which is no ValueError) or spend long on it.
MAX_ATTACHMENT_BYTES = 4096
MAX_ATTACHMENT_DEPTH = 8  # arrays and objects, the attachment's own object included: room for any seq a client echoes


def parse_attachment(raw: Any) -> dict[str, Any]:
    """A query's or reply's attachment (bytes, or Zenoh's ZBytes): a UTF-8 JSON object (NaN and infinities
    refused) of at most MAX_ATTACHMENT_BYTES and MAX_ATTACHMENT_DEPTH, or {} when absent. Raises ValueError naming
    what is wrong."""
    if raw is None:
        return {}
    if not isinstance(raw, bytes):
        raw = raw.to_bytes()
    if len(raw) > MAX_ATTACHMENT_BYTES:
        raise ValueError(f"the attachment has {len(raw)} bytes; the size limit is {MAX_ATTACHMENT_BYTES}")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(f"the attachment is not UTF-8 ({err.reason} at byte {err.start})") from None
    check_depth(raw, MAX_ATTACHMENT_DEPTH)
    meta = _STRICT_JSON.decode(text)
    if not isinstance(meta, dict):
        raise ValueError("the attachment must be a JSON object")
    return meta


def check_depth(raw: bytes, limit: int) -> None:
    """Raise ValueError when JSON text nests arrays and objects deeper than `limit` (brackets inside strings do not
    count). Linear, without recursion; UTF-8 continuation bytes are never ASCII, so bytes can be scanned as they are."""
    if raw.count(b"[") + raw.count(b"{") <= limit:
        return  # the usual attachment: too few brackets to nest deeper, in strings or not
    depth, in_string, escaped = 0, False, False
    for byte in raw:
        if escaped:
            escaped = False  # the byte after a backslash, in a string
        elif in_string:
            escaped, in_string = byte == 0x5C, byte != 0x22  # a backslash escapes the next byte; a quote ends it
        elif byte == 0x22:
            in_string = True
        elif byte in b"[{":
            depth += 1
            if depth > limit:
                raise ValueError(f"the attachment nests deeper than the depth limit of {limit}")
        elif byte in b"]}":
            depth -= 1


def _no_constant(name: str):
    raise ValueError(f"the attachment holds {name}, which is not JSON")


# One decoder for every attachment: json.loads(parse_constant=...) builds a new one per call.
_STRICT_JSON = json.JSONDecoder(parse_constant=_no_constant)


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


HOLD_KINDS = ("velocity", "delta", "absolute", "gripper")  # what each action channel is (docs/embodiments.md)


def channel_kinds(spec: dict) -> tuple[list[str], list[int | None]]:
    """Each action channel's kind and, for an absolute channel, the observation dimension that reads its joint.
    A spec written before channels had kinds: gripper on `channels.gripper`, velocity elsewhere. ValueError names a
    malformed entry."""
    channels, act_dim = spec["channels"], int(spec.get("act_dim", len(spec["hold_action"])))
    kinds = channels.get("kinds")
    if kinds is None:
        grippers = set(channels["gripper"])
        return ["gripper" if c in grippers else "velocity" for c in range(act_dim)], [None] * act_dim
    readings = channels.get("readings") or [None] * act_dim
    if len(kinds) != act_dim or len(readings) != act_dim or not set(kinds) <= set(HOLD_KINDS):
        raise ValueError(f"the spec's channels.kinds must be {act_dim} of {list(HOLD_KINDS)}, with one reading each")
    for c, (kind, reading) in enumerate(zip(kinds, readings, strict=True)):
        if kind == "absolute" and not (type(reading) is int and 0 <= reading < int(spec.get("obs_dim", reading + 1))):
            raise ValueError(f"the spec's absolute action channel {c} names no observation dimension to hold at")
    return list(kinds), list(readings)


def hold_action(spec: dict, last_action: np.ndarray | None, obs: np.ndarray | None = None) -> np.ndarray:
    """What a robot does with no fresh action, per channel kind: zero on a velocity or delta channel (the spec's
    `hold_action`); the last command on a gripper (a zero there could open the hand), the spec's value before any;
    on an absolute channel the last action applied, and before any the robot's own reading of that joint in `obs`
    (zero would send the arm across its workspace). ValueError when an absolute channel has neither."""
    hold = np.asarray(spec["hold_action"], dtype=np.float32).copy()
    kinds, readings = channel_kinds(spec)
    kept = [c for c, kind in enumerate(kinds) if kind in ("gripper", "absolute")]
    if last_action is not None:
        hold[kept] = np.asarray(last_action, dtype=np.float32)[kept]
        return hold
    absolute = [c for c, kind in enumerate(kinds) if kind == "absolute"]
    if absolute:
        if obs is None:
            raise ValueError("an absolute action channel holds at the robot's reading, and none was given")
        hold[absolute] = np.asarray(obs, dtype=np.float32)[[readings[c] for c in absolute]]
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
