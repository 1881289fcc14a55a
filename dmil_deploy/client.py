"""The robot side of the protocol (docs/protocol.md): `ActClient` over Zenoh, and `ServerClient` over HTTP
(server_client.py, re-exported here).

`ActClient.act(obs)` never hangs and never repeats stale motion: it sends the observation with a fresh `seq`,
waits at most `timeout` (default: one control period), discards late replies, and on a timeout, an error or
"no server serves this robot" returns the model's hold action and counts the miss: per channel kind, zero on a
velocity or delta channel, the last command on a gripper, and on an absolute channel the last target applied (before
any, the robot's own reading of that joint in the observation it was asked about: never zero).

Given the robot's reply key (what `PUT /robots/{id}` and `/adapt` return), it signs its queries and accepts only
replies signed with that key: a reply from anyone else is dropped and counted (`stats.forged`).
Without the key it warns (`UnsignedRepliesWarning`) unless told `unsigned=True`: it would apply anyone's actions.
"""

from __future__ import annotations

import json
import secrets
import time
import warnings
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from dmil_deploy.protocol import (
    DEFAULT_ENDPOINT,
    PREFIX,
    Signer,
    act_key,
    decode_floats,
    encode_floats,
    error_reason,
    hold_action,
    parse_attachment,
    query_attachment,
    signer,
    spec_key,
    zenoh_config,
)
from dmil_deploy.server_client import HTTPError, ServerClient  # the HTTP side, re-exported

__all__ = [
    "PREFIX", "ActClient", "ActResult", "HTTPError", "NoServer", "RemotePolicy", "ServerClient",
    "UnsignedRepliesWarning", "error_reply_reason", "open_session",
]  # fmt: skip

error_reply_reason = error_reason  # the name this module has always exported


@dataclass
class ActResult:
    action: np.ndarray
    fresh: bool  # False: the hold action (see `reason`)
    skill: int = -1
    version: int = -1
    stopped: bool = False
    latency_us: float = 0.0  # round trip seen by the client
    compute_us: float = 0.0  # server-side compute
    reason: str = ""  # why the hold action: timeout, no_server, error:<code>


@dataclass
class ActStats:
    sent: int = 0
    fresh: int = 0
    misses: Counter = field(default_factory=Counter)
    latencies_us: list[float] = field(default_factory=list)
    forged: int = 0  # replies dropped because they were not signed with the robot's reply key

    def percentile(self, q: float) -> float:
        return float(np.percentile(self.latencies_us, q)) if self.latencies_us else float("nan")


def open_session(endpoints: list[str] | None = None, mode: str = "client", config_file: str | None = None):
    """A Zenoh session for a robot: connects to `endpoints` (the server's, by default on loopback), or follows
    `config_file` (TLS, authentication)."""
    import zenoh

    return zenoh.open(zenoh_config(mode, connect=endpoints or [DEFAULT_ENDPOINT], config_file=config_file))


class NoServer(RuntimeError):
    pass


class UnsignedRepliesWarning(UserWarning):
    """An `ActClient` without the robot's reply key: it takes any reply on the act key for the server's, a forger's
    included (docs/protocol.md, "Who may drive a robot")."""


def warn_unsigned(robot_id: str, reply_key: str | None, unsigned: bool) -> None:
    """Warn (at the caller of `ActClient(...)`) when replies will not be verified and the caller did not say so."""
    if reply_key is not None and unsigned:
        raise ValueError("unsigned=True with a reply_key: pass one or the other")
    if reply_key is None and not unsigned:
        warnings.warn(
            f"ActClient for robot {robot_id!r} has no reply_key, so it cannot tell the server's replies from a "
            "forger's: pass the reply_key that PUT /robots/{id} or POST /adapt returned (or unsigned=True to accept "
            "unverified replies knowingly)",
            UnsignedRepliesWarning,
            stacklevel=3,
        )


def reply_meta(sample) -> dict | None:
    """A reply's attachment; None when it is malformed (a forger's, say), so that the reply is passed over and the
    others are still read."""
    try:
        return parse_attachment(sample.attachment)
    except ValueError:
        return None


def wait_for_match(querier, deadline: float) -> bool:
    """Wait (until `deadline`, monotonic) for a queryable that matches `querier` to be known to this session."""
    while not querier.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.001)
    return True


class ActClient:
    """One robot's action client: a reusable Zenoh querier with a timeout near the control period. `reply_key`
    (hex, from `PUT /robots/{id}` or `/adapt`): sign queries and accept only replies signed with it; without it the
    client warns (UnsignedRepliesWarning) unless `unsigned=True` says that unverified replies are meant. `embodiment`
    (name/version, e.g. "panda-robosuite/4": what this robot's observations are): refuse (EmbodimentMismatch) a
    robot whose model was made for another."""

    def __init__(
        self,
        session,
        robot_id: str,
        timeout: float | None = None,
        spec: dict | None = None,
        spec_timeout: float = 2.0,
        reply_key: str | None = None,
        embodiment: str | None = None,
        unsigned: bool = False,
    ) -> None:
        import zenoh

        from dmil_deploy.embodiments import check_robot

        warn_unsigned(robot_id, reply_key, unsigned)  # first: a client that then finds no server was still unsafe

        self.session, self.robot_id, self.reply_key = session, robot_id, reply_key
        self.nonce = secrets.token_hex(8)  # binds the server's signed replies to this client's queries
        self.stats = ActStats()
        deadline = time.monotonic() + spec_timeout
        self.spec = spec or self.fetch_spec(spec_timeout)
        if embodiment is not None:
            check_robot(self.spec, embodiment)
        self.obs_dim, self.act_dim = int(self.spec["obs_dim"]), int(self.spec["act_dim"])
        self.timeout = timeout if timeout is not None else 1.0 / float(self.spec["control_rate_hz"])
        # every reply reaches us (Zenoh's default keeps one per key, which may be a forger's), and the first query
        # waits until the robot's queryable is known here (a peer learns of it a few ms after it is declared)
        self.querier = session.declare_querier(
            act_key(robot_id), timeout=self.timeout, consolidation=zenoh.ConsolidationMode.NONE
        )
        wait_for_match(self.querier, deadline)
        self.last_action: np.ndarray | None = None  # what the robot last applied: fresh, or a hold
        self.seq = 0
        # an optional episode mark sent with each act query (docs/protocol.md): a recording server closes its open
        # episode where the mark changes (e.g. set it to the episode's number at each reset); None sends none
        self.episode: str | int | None = None

    def _signer(self, kind: str) -> Signer:
        """The `Signer` of this client's messages of `kind` (the robot and the nonce absorbed once; protocol.signer
        keeps it, and a changed reply key or nonce finds another)."""
        return signer(self.reply_key, kind, self.robot_id, self.nonce)

    def _attachment(self, kind: str, seq: int, payload: bytes, budget_us: float | None = None) -> bytes:
        mac = None if self.reply_key is None else self._signer(kind).mac(seq, payload)
        return query_attachment(seq, self.nonce, mac, budget_us, self.episode if kind == "act-query" else None)

    def _signed(self, meta: dict, kind: str, *parts) -> bool:
        """Whether a reply is the server's (always, without a reply key); counts one that is not."""
        if self.reply_key is None or self._signer(kind).verify(meta.get("mac"), *parts):
            return True
        self.stats.forged += 1
        return False

    def fetch_spec(self, timeout: float) -> dict:
        import zenoh

        deadline = time.monotonic() + timeout
        querier = self.session.declare_querier(
            spec_key(self.robot_id), timeout=min(timeout, 1.0), consolidation=zenoh.ConsolidationMode.NONE
        )
        try:
            wait_for_match(querier, deadline)
            while True:
                for r in querier.get(attachment=self._attachment("spec-query", 0, b"")):
                    if r.ok is None:
                        continue
                    payload = r.ok.payload.to_bytes()
                    if self._signed(reply_meta(r.ok) or {}, "spec-reply", payload):
                        return json.loads(payload)
                if time.monotonic() >= deadline:
                    raise NoServer(f"no server serves robot {self.robot_id!r} (no reply to its spec query)")
                time.sleep(0.05)
        finally:
            querier.undeclare()

    def hold_action(self, obs=None) -> np.ndarray:
        """What the robot applies with no fresh action (see the module's docstring). Before any act, an absolute
        channel needs the robot's reading: `obs`, the observation vector (ValueError without it)."""
        return hold_action(self.spec, self.last_action, None if obs is None else np.asarray(obs, np.float32))

    def act(self, obs) -> ActResult:
        obs = np.ascontiguousarray(obs, dtype="<f4")
        if obs.shape != (self.obs_dim,):
            raise ValueError(f"observation has shape {obs.shape}; the model expects ({self.obs_dim},)")
        self.seq += 1
        seq = self.seq
        self.stats.sent += 1
        start = time.perf_counter()
        reason = "no_server"
        try:
            payload = encode_floats(obs)
            attachment = self._attachment("act-query", seq, payload, self.timeout * 1e6)
            replies = self.querier.get(payload=payload, attachment=attachment)
            for reply in replies:
                if reply.ok is None:
                    reason = error_reason(reply.err.payload.to_bytes())
                    continue
                meta = reply_meta(reply.ok)
                if meta is None:
                    reason = "error:bad_reply"
                    continue
                if meta.get("seq") != seq:  # a late reply to an earlier query
                    continue
                raw = reply.ok.payload.to_bytes()
                action = decode_floats(raw, self.act_dim)
                if action is None:
                    reason = "error:bad_reply"
                    continue
                signed = (seq, meta.get("version"), meta.get("skill"), meta.get("stopped"), raw)
                if not self._signed(meta, "act-reply", *signed):
                    reason = "forged"
                    continue
                latency = (time.perf_counter() - start) * 1e6
                if latency > self.timeout * 1e6:
                    reason = "timeout"
                    continue
                self.last_action = action.copy()
                self.stats.fresh += 1
                self.stats.latencies_us.append(latency)
                return ActResult(
                    self.last_action,
                    True,
                    int(meta.get("skill", -1)),
                    int(meta.get("version", -1)),
                    bool(meta.get("stopped", False)),
                    latency,
                    float(meta.get("compute_us", 0.0)),
                )
            if (time.perf_counter() - start) >= self.timeout * 0.95 and reason == "no_server":
                reason = "timeout"
        except Exception as err:
            reason = f"error:{type(err).__name__}"
        self.stats.misses[reason] += 1
        self.last_action = self.hold_action(obs)  # what the robot applies now: an absolute channel stays held there
        return ActResult(self.last_action, False, latency_us=(time.perf_counter() - start) * 1e6, reason=reason)

    def close(self) -> None:
        self.querier.undeclare()


class RemotePolicy:
    """A robot's `ActClient` as a policy (`policy_interface.Policy`): `act(obs) -> (action, skill)`, the hold
    action (skill -1) on a miss. `late` counts fresh replies that took longer than `deadline_us`; `last` is the last
    `ActResult` (version, latency, why it held)."""

    def __init__(self, client: ActClient, deadline_us: float | None = None) -> None:
        self.client, self.deadline_us = client, deadline_us
        self.late = 0
        self.last: ActResult | None = None
        self.episodes = 0  # reset() calls: with a tag of this policy's own, the episode mark of its act queries
        self._tag = secrets.token_hex(4)  # so that another client's (or a restarted one's) first mark differs

    def act(self, obs) -> tuple[np.ndarray, int]:
        r = self.last = self.client.act(obs)
        if r.fresh and self.deadline_us is not None and r.latency_us > self.deadline_us:
            self.late += 1
        return r.action, r.skill

    def reset(self) -> None:
        """A new episode: the act queries from now on carry a new episode mark ("<tag>-1", "<tag>-2", ...;
        docs/protocol.md), so the server starts one too (a policy conditioned on its demonstration looks it up
        from its start again; a recording server closes the episode file it had open)."""
        self.episodes += 1
        self.client.episode = f"{self._tag}-{self.episodes}"
