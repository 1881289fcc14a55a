"""The Zenoh side of the server: per-robot `act` and `spec` queryables, the server's liveliness token, and one
owner token per robot it serves.

Key space (protocol version 1, docs/protocol.md):
    dmil/@v1/robots/<robot_id>/act         query: obs as raw little-endian float32; reply: action as float32
    dmil/@v1/robots/<robot_id>/spec        reply: the model's spec as JSON
    dmil/@v1/servers/<server_id>           liveliness token while the server is up
    dmil/@v1/owners/<robot_id>/<server_id> liveliness token while the server owns (serves) the robot
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from typing import TYPE_CHECKING, Any

import zenoh

from dmil_deploy.fleet import owners, servers
from dmil_deploy.protocol import (
    act_key,
    act_reply_mac,
    decode_floats,
    encode_floats,
    error_payload,
    hold_action,
    owner_key,
    parse_attachment,
    reply_attachment,
    server_key,
    spec_key,
    spec_reply_mac,
    verify,
)
from dmil_deploy.settings import InputError
from server.recorder import Recorder
from server.spec import robot_spec

if TYPE_CHECKING:
    from server.metrics import Metrics
    from server.rate_limit import RateLimit
    from server.registry import Registry, Robot


class Staleness:
    """How long a query waited before the server got to it, without synchronised clocks: per client (robot and
    nonce), the delay `now - sent_us` minus the smallest delay seen from that client (the clocks' offset plus the
    transport's floor). The smallest is forgotten every `window_s`, so that clock drift cannot accumulate."""

    def __init__(self, window_s: float = 60.0, max_clients: int = 4096) -> None:
        self.window_us, self.max_clients = window_s * 1e6, max_clients
        self.floor: dict[tuple, tuple[float, float]] = {}  # client -> (smallest delay, when it was set)

    def waited_us(self, client: tuple, sent_us: Any) -> float:
        """How long past its fastest this client's query waited (0 when unknown)."""
        if not isinstance(sent_us, int | float) or isinstance(sent_us, bool):
            return 0.0
        now = time.time() * 1e6
        delay = now - sent_us
        floor, since = self.floor.get(client, (None, now))
        if floor is None or delay < floor or now - since > self.window_us:
            if len(self.floor) >= self.max_clients:
                self.floor.clear()
            self.floor[client] = (delay, now)
            return 0.0
        return delay - floor


READS = ("open", "robots")  # who may query act / spec: anyone, or only a client holding the robot's reply key


class ZenohServer:
    def __init__(
        self, session: zenoh.Session, registry: Registry, metrics: Metrics, server_id: str, reads: str = "open",
        routed: bool = False, rate_limit: RateLimit | None = None, recorder: Recorder | None = None,
    ) -> None:  # fmt: skip
        if reads not in READS:
            raise ValueError(f"reads must be one of {READS}, not {reads!r}")
        self.session, self.registry, self.metrics, self.server_id = session, registry, metrics, server_id
        self.reads, self.routed = reads, routed  # routed: a Zenoh client, which reaches the others through a router
        self.rate_limit = rate_limit  # --max-action-delta (server/rate_limit.py); None: actions served as computed
        self.staleness = Staleness()
        self.recorder = recorder if recorder is not None else Recorder(None, metrics)  # none: records nothing
        self.queryables: dict[str, tuple[Robot, list]] = {}
        self.owned: dict[str, zenoh.LivelinessToken] = {}  # robot id -> this server's owner token
        self.lock = threading.Lock()  # queryables and owned
        self.claiming = threading.Lock()  # one claim at a time: a claim is a declaration, then a question
        if server_id in servers(session):  # two servers of one id would each take the other's robots for its own
            raise RuntimeError(f"another server with id {server_id!r} is up on this Zenoh network")
        self.token = session.liveliness().declare_token(server_key(server_id))

    # -- ownership (docs/protocol.md, "Several servers"): one owner token per robot served
    def claim(self, robot_id: str, timeout: float = 2.0) -> str | None:
        """Make this server the robot's owner, unless another server is: then withdraw, and return that server's
        id. The token is declared before the question, so that of two servers claiming one robot at once through
        one router, at least one sees the other's token (each token reaches the router before its own question)."""
        with self.claiming:
            with self.lock:
                if robot_id in self.owned:
                    return None
                self._hold_token(robot_id)
            others = owners(self.session, robot_id, timeout) - {self.server_id}
            if others:
                self.release(robot_id)
                return min(others)
            return None

    def sees_the_fleet(self) -> bool:
        """Whether a claim can see the other servers' tokens: a client session sees them only through its router."""
        return not self.routed or bool(list(self.session.info.routers_zid()))

    def _hold_token(self, robot_id: str) -> None:
        """Declare this server's owner token of the robot, once (under self.lock)."""
        if robot_id not in self.owned:
            self.owned[robot_id] = self.session.liveliness().declare_token(owner_key(robot_id, self.server_id))

    def release(self, robot_id: str) -> None:
        """Withdraw a claim that did not become a served robot."""
        with self.lock:
            if robot_id not in self.queryables and robot_id in self.owned:
                self.owned.pop(robot_id).undeclare()

    # -- robots (a robot id re-registered after a delete is a new Robot object with queryables of its own)
    def serve(self, robot: Robot) -> None:
        with self.lock:
            current = self.queryables.get(robot.robot_id)
            if current is not None and current[0] is robot:
                return
            if current is not None:
                self._undeclare(current[1])
            act = self.session.declare_queryable(act_key(robot.robot_id), lambda q, r=robot: self._on_act(q, r))
            spec = self.session.declare_queryable(spec_key(robot.robot_id), lambda q, r=robot: self._on_spec(q, r))
            self.queryables[robot.robot_id] = (robot, [act, spec])
            self._hold_token(robot.robot_id)  # claimed before, as a rule: then this keeps the claim's token

    def unserve(self, robot: Robot) -> None:
        """Stop answering for the robot and withdraw its owner token; return once the network no longer shows the
        token, so that another server may claim the robot as soon as its DELETE has been answered."""
        with self.lock:
            current = self.queryables.get(robot.robot_id)
            if current is None or current[0] is not robot:
                return
            del self.queryables[robot.robot_id]
            self._undeclare([*current[1], self.owned.pop(robot.robot_id)])
        self._await_withdrawal(robot.robot_id)

    def _await_withdrawal(self, robot_id: str, timeout: float = 2.0) -> bool:
        """Ask for the robot's owners until this server is not among them (at most `timeout` s). A Zenoh link keeps
        its messages in order, so the first answer from a router or peer already follows the token's withdrawal."""
        deadline = time.monotonic() + timeout
        while self.server_id in owners(self.session, robot_id, timeout):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    @staticmethod
    def _undeclare(queryables: list) -> None:
        for q in queryables:
            with contextlib.suppress(Exception):
                q.undeclare()

    def close(self) -> None:
        with self.lock:
            for _, queryables in self.queryables.values():
                self._undeclare(queryables)
            self._undeclare(list(self.owned.values()))
            self.queryables.clear()
            self.owned.clear()
        self.token.undeclare()

    # -- handlers (run on Zenoh's threads; never raise)
    def _check_reader(self, query: zenoh.Query, robot: Robot, kind: str, key: str, payload: bytes) -> dict:
        """The query's attachment; in the protected reads mode, refuse a wildcard query or one not signed with the
        robot's reply key (InputError)."""
        meta = parse_attachment(query.attachment)
        if self.reads == "robots":
            if str(query.key_expr) != key:
                raise InputError("wildcard", f"this server answers only {key} itself, not {query.key_expr}")
            signed = (kind, robot.robot_id, meta.get("nonce"), meta.get("seq"), payload)
            if not verify(meta.get("mac"), robot.reply_key, *signed):
                raise InputError("unauthorized", "the query is not signed with this robot's reply key")
        return meta

    def _on_act(self, query: zenoh.Query, robot: Robot) -> None:
        start = time.perf_counter()
        try:
            if robot.failure is not None:
                raise InputError("robot_failed", f"robot {robot.robot_id!r} was set aside at start-up: {robot.failure}")
            raw = query.payload.to_bytes() if query.payload is not None else b""
            meta = self._check_reader(query, robot, "act-query", act_key(robot.robot_id), raw)
            budget = meta.get("budget_us")
            if isinstance(budget, int | float) and not isinstance(budget, bool):
                waited = self.staleness.waited_us((robot.robot_id, meta.get("nonce")), meta.get("sent_us"))
                if waited > budget:  # the client has given up on it: computing it would only delay the next
                    self.metrics.drop(robot.robot_id)
                    robot.live.drop()
                    return
            seq = meta.get("seq")
            # one read: an adaptation, rollback or rebind swaps this reference; the policy and the spec (its own
            # bundle's, which its model name may no longer serve) come from the same one
            active = robot.active
            spec = active.bundle.spec
            obs_dim = spec["obs_dim"]
            obs = decode_floats(raw, obs_dim)
            if obs is None:
                raise InputError(
                    "bad_size",
                    f"observation must be {obs_dim} little-endian float32 ({4 * obs_dim} bytes); got {len(raw)} bytes",
                )
            active.policy.mark_episode(meta.get("episode"))  # a conditioned policy starts its lookup again
            action, skill = (None, -1) if robot.stopped else active.policy.act(obs)
            action, stopped = self._served(robot, spec, action, obs)
            payload, skill = encode_floats(action), int(skill)
            mac = act_reply_mac(robot.reply_key, robot.robot_id, meta.get("nonce"), seq, active.version, skill,
                                stopped, payload)  # fmt: skip
            compute_us = (time.perf_counter() - start) * 1e6
            attachment = reply_attachment(seq, active.version, skill, compute_us, stopped, mac)
            query.reply(query.key_expr, payload, attachment=attachment)
            self.metrics.act(robot.robot_id, compute_us)
            robot.live.act(start, compute_us, skill, active.version)  # one deque append (server/live.py)
            self.recorder.act(robot, active, meta, raw, payload, skill, stopped, compute_us)  # a queue put, or nothing
        except InputError as err:
            self._error(query, err.code, err.detail, robot, "act")
        except (ValueError, AttributeError) as err:  # e.g. an attachment that is not JSON
            self._error(query, "bad_request", str(err), robot, "act")
        except Exception as err:
            self._error(query, "internal", f"{type(err).__name__}: {err}", robot, "act")

    def _served(self, robot: Robot, spec: dict, action, obs) -> tuple[Any, bool]:
        """The action as it is sent, and from now on the robot's last action; and whether the robot is stopped. A
        stopped robot (`action` None, or stopped while it was computed) is sent its hold action (its kinds: zero
        motion, the last gripper command, an absolute channel's last target or, before any, its reading in `obs`).
        With --max-action-delta, each limited channel's change from the last action sent (none yet: the hold action)
        is clipped to its delta."""
        limited = False
        with robot.act_lock:  # the reference is read and replaced as one step; a stop takes the same lock
            if action is None or robot.stopped:
                action = robot.last_action = hold_action(spec, robot.last_action, obs)
                return action, True
            if self.rate_limit is not None:
                reference = robot.last_action if robot.last_action is not None else hold_action(spec, None, obs)
                action, limited = self.rate_limit.limit(robot.model, spec, action, reference)
            robot.last_action = action
        if limited:
            self.metrics.rate_limited(robot.robot_id)
        return action, False

    def _error(self, query: zenoh.Query, code: str, detail: str, robot: Robot, where: str) -> None:
        self.metrics.error(code)
        robot.live.error(code, detail, where)
        self.recorder.refused(robot, code, where)
        with contextlib.suppress(Exception):  # the querier may be gone
            query.reply_err(error_payload(code, detail))

    def _on_spec(self, query: zenoh.Query, robot: Robot) -> None:
        try:
            if robot.failure is not None:
                raise InputError("robot_failed", f"robot {robot.robot_id!r} was set aside: {robot.failure}")
            meta = self._check_reader(query, robot, "spec-query", spec_key(robot.robot_id), b"")
            payload = json.dumps(robot_spec(self.registry, robot)).encode()
            mac = spec_reply_mac(robot.reply_key, robot.robot_id, meta.get("nonce"), payload)
            query.reply(query.key_expr, payload, attachment=json.dumps({"mac": mac}).encode())
        except InputError as err:
            self._error(query, err.code, err.detail, robot, "spec")
        except (ValueError, AttributeError) as err:
            self._error(query, "bad_request", str(err), robot, "spec")
        except Exception as err:
            self._error(query, "internal", f"{type(err).__name__}: {err}", robot, "spec")
