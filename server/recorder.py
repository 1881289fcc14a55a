"""The flight recorder (docs/deployment.md, "Recording"): every act of a recording robot (what it sent, what it was
served, skill, version, compute time) and the code of every act query refused, one MCAP file per episode
(dmil_deploy/data/recorded.py) under the record directory (server/recordings.py).

Off the act path: a reply, once sent, puts one tuple on a bounded queue (`act`, `refused`); a writer thread of its
own takes what has come every 20 ms, encodes and writes it. A full queue drops the frame and counts it
(dmil_record_dropped_total): the act path never waits on the disk. An episode is one robot's acts under one policy
(the same `Active`) and one stopped state; it closes when that changes (a stop or resume, an adaptation, a rollback
or rebind, a delete), when recording is turned off, after `idle_s` without an act, after `max_frames`, at shutdown,
or on a client's mark (an act whose attachment's `episode` differs from the open episode's: advisory, it only ever
closes one).

Each episode is written to a hidden temporary and renamed into place when finished (a kill -9 leaves only whole
files). The files are held to `max_bytes` (the oldest of any robot deleted first) and `max_episodes` per robot. An
episode that alone outgrows the budget, or a failed write (a full disk), stops recording for every robot with a
counted error (dmil_record_errors_total{reason}); serving goes on. `POST /robots/{id}/record {"on": true}` arms it
again."""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from dmil_deploy.data.recorded import EpisodeWriter
from server.errors import ServerError
from server.metrics import Metrics
from server.recordings import EpisodeFile, Recordings, episode_name
from server.registry import Active, Robot
from server.settings import RecordSettings

log = logging.getLogger("dmil.server")
MARK_CHARS = 64  # a client's episode mark as kept
DRAIN_S, BATCH = 0.02, 64  # the writer thread takes what the act path queued every 20 ms, 64 at a time
# ... and blocks for YIELD_S after every YIELD_EVERY frames (about 40 us of Python each): a thread running Python
# keeps the interpreter lock up to its switch interval (5 ms), so an act reply would otherwise wait out a batch
YIELD_EVERY, YIELD_S = 4, 0.0001
ENDS = ("deleted", "recording off")  # changes that close a robot's episode whatever its state


class Act(NamedTuple):  # built on the act path: a tuple's cost
    robot: Robot
    active: Active
    t_ns: int
    meta: dict
    raw: bytes  # the observation as received (float32)
    payload: bytes  # the action as sent (float32)
    skill: int
    stopped: bool
    compute_us: float


class Refused(NamedTuple):
    robot: Robot
    t_ns: int
    code: str


class Change(NamedTuple):
    """The robot's state after a change: an open episode of another state closes."""

    robot: Robot
    reason: str


@dataclass
class Open:
    robot: Robot
    active: Active
    stopped: bool
    mark: str | None
    writer: EpisodeWriter
    name: str
    started: float
    last: float  # time.monotonic() of its last act


_STOP = object()


def mark_of(meta: dict) -> str | None:
    mark = meta.get("episode")
    if isinstance(mark, str | int) and not isinstance(mark, bool):
        return str(mark)[:MARK_CHARS]
    return None


class Recorder:
    def __init__(self, settings: RecordSettings | None, metrics: Metrics) -> None:
        self.settings, self.metrics = settings, metrics
        self.fault: str | None = None if settings is not None else "no record directory"
        self.all = settings is not None and settings.record_all
        if settings is None:
            return
        import mcap.writer  # noqa: F401 (imported now, not by the writer thread while it holds the interpreter)

        self.store = Recordings(settings.root)
        self.store.scan()
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.open: dict[str, Open] = {}  # robot id -> its open episode (writer thread only)
        self.count = 0
        self.thread = threading.Thread(target=self._run, name="dmil-recorder", daemon=True)
        self.thread.start()

    # -- called by the act path (server/zenoh_io.py), after the reply is sent: a check, then one put
    def act(self, robot: Robot, active: Active, meta: dict, raw: bytes, payload: bytes, skill: int, stopped: bool,
            compute_us: float) -> None:  # fmt: skip
        if self.recording(robot) and self._room():
            self.queue.put(Act(robot, active, time.time_ns(), meta, raw, payload, skill, stopped, compute_us))

    def refused(self, robot: Robot, code: str, where: str) -> None:
        if where == "act" and robot.active is not None and self.recording(robot) and self._room():
            self.queue.put(Refused(robot, time.time_ns(), code))

    def recording(self, robot: Robot) -> bool:
        on = robot.recording
        return (self.all if on is None else on) and self.fault is None

    def _room(self) -> bool:
        if self.queue.qsize() < self.settings.queue:
            return True
        self.metrics.record_dropped()
        return False

    # -- called by the use cases (server/service.py) and the routes
    def changed(self, robot: Robot, reason: str) -> None:
        """The robot was stopped, resumed, adapted, rolled back, rebound or deleted."""
        if self.settings is not None:
            self.queue.put(Change(robot, reason))

    def switch(self, robot: Robot, on: bool) -> None:
        """Record this robot or not (POST /robots/{id}/record); turning one on arms a stopped recorder again."""
        if self.settings is None:
            raise ServerError(409, "recording_unavailable", "this server has no record directory")
        robot.recording = on
        if on:
            self.fault = None
        else:
            self.queue.put(Change(robot, "recording off"))

    def close(self, timeout: float = 10.0) -> None:
        """Finish the open episodes (at shutdown)."""
        if self.settings is not None and self.thread.is_alive():
            self.queue.put(_STOP)
            self.thread.join(timeout)

    # -- the writer thread
    def _run(self) -> None:
        """Wake every DRAIN_S and write what has come: one wake-up per act would hand the interpreter lock back and
        forth with the act path's threads hundreds of times a second (each hand-over a scheduling delay for them on
        a busy machine)."""
        next_idle, items = time.monotonic(), []
        while True:
            time.sleep(DRAIN_S if len(items) < BATCH else 0)  # a backlog: only yield the lock, then go on
            items = self._drain()
            for i, item in enumerate(items):
                if item is _STOP:
                    self._close_all("shutdown")
                    return
                self._guarded(self._handle, item)
                if i % YIELD_EVERY == YIELD_EVERY - 1:  # block briefly: an act reply waiting for the lock takes it now
                    time.sleep(YIELD_S)
            if time.monotonic() >= next_idle:
                next_idle = time.monotonic() + min(0.25, self.settings.idle_s / 4)
                self._guarded(self._close_idle)
            if self.open:
                self._guarded(self._hold_budget)

    def _drain(self) -> list:
        """At most BATCH items: the interpreter lock is held for a few milliseconds at a time, never for a backlog."""
        items: list = []
        try:
            while len(items) < BATCH:
                items.append(self.queue.get_nowait())
        except queue.Empty:
            pass
        return items

    def _guarded(self, work: Any, *args: Any) -> None:
        try:
            work(*args)
        except OSError as err:  # a full disk, a directory that cannot be made: stop recording, keep serving
            self._fail("disk", f"{type(err).__name__}: {err}")
        except Exception as err:
            log.exception("recorder: unexpected failure")
            self._fail("internal", f"{type(err).__name__}: {err}")

    def _handle(self, item: Any) -> None:
        if isinstance(item, Change):
            ep, robot = self.open.get(item.robot.robot_id), item.robot
            if ep is not None and (item.reason in ENDS or not self._same(ep, robot, robot.active, robot.stopped, None)):
                self._close(ep, item.reason)
            return
        if self.fault is not None:
            return  # queued before recording stopped
        if isinstance(item, Refused):
            ep = self.open.get(item.robot.robot_id) or self._start(item.robot, item.robot.active, False, None)
            ep.writer.error(item.t_ns, None, item.code)
            return
        self._frame(item)

    def _frame(self, act: Act) -> None:
        mark = mark_of(act.meta)
        ep = self.open.get(act.robot.robot_id)
        if ep is not None and not self._same(ep, act.robot, act.active, act.stopped, mark):
            self._close(ep, self._why(ep, act, mark))
            ep = None
        if ep is None:
            ep = self._start(act.robot, act.active, act.stopped, mark)
        seq = act.meta.get("seq")
        seq = seq if type(seq) is int else None
        obs = np.frombuffer(act.raw, "<f4").tolist()
        action = np.frombuffer(act.payload, "<f4").tolist()
        ep.writer.frame(act.t_ns, seq, obs, action, act.skill, act.active.version, act.stopped, act.compute_us)
        ep.last = time.monotonic()
        if ep.writer.frames >= self.settings.max_frames:
            self._close(ep, "length")

    @staticmethod
    def _same(ep: Open, robot: Robot, active: Active, stopped: bool, mark: str | None) -> bool:
        """Whether an act (or a robot's state) belongs to the open episode."""
        return ep.robot is robot and ep.active is active and ep.stopped == stopped and mark in (None, ep.mark)

    @staticmethod
    def _why(ep: Open, act: Act, mark: str | None) -> str:
        if ep.robot is not act.robot:
            return "deleted"
        if ep.active is not act.active:
            return "new policy"
        return ("stopped" if act.stopped else "resumed") if ep.stopped != act.stopped else "client mark"

    def _start(self, robot: Robot, active: Active, stopped: bool, mark: str | None) -> Open:
        now = time.time()
        self.count += 1
        name = episode_name(now, self.count)
        folder = self.settings.root / robot.robot_id
        folder.mkdir(parents=True, exist_ok=True)
        spec = active.bundle.spec
        writer = EpisodeWriter(folder / f"{name}.mcap", spec.get("obs_names"), spec.get("act_names"))
        ep = self.open[robot.robot_id] = Open(robot, active, stopped, mark, writer, name, now, time.monotonic())
        return ep

    def _close(self, ep: Open, reason: str) -> None:
        del self.open[ep.robot.robot_id]
        spec, robot = ep.active.bundle.spec, ep.robot
        meta = {
            "robot_id": robot.robot_id, "episode": ep.name, "task": robot.robot_id, "model": robot.model,
            "bundle": ep.active.bundle.digest, "version": ep.active.version, "embodiment": spec.get("embodiment"),
            "control_rate_hz": spec.get("control_rate_hz"), "obs_names": spec.get("obs_names"),
            "act_names": spec.get("act_names"), "action_kinds": (spec.get("channels") or {}).get("kinds"),
            "obs_slots": [[k.get("source_key") or k["key"], k["dim"]] for k in spec.get("obs_keys", [])],
            "started": ep.started, "closed": time.time(), "closed_by": reason, "mark": ep.mark,
            "stopped": ep.stopped, "frames": ep.writer.frames, "errors": ep.writer.errors,
        }  # fmt: skip
        try:
            size = ep.writer.finish(meta)
        except BaseException:
            ep.writer.abort()
            raise
        if size > self.settings.max_bytes:  # never kept: it alone is over the budget
            ep.writer.path.unlink(missing_ok=True)
            self._fail("budget", f"episode {ep.name} of robot {robot.robot_id!r} ({size} bytes) alone is over "
                                 f"--record-max-gb ({self.settings.max_bytes} bytes)")  # fmt: skip
            return
        self.store.add(EpisodeFile(robot.robot_id, ep.name, size, meta))
        self.metrics.record_episode()
        self.metrics.record_deleted(self.store.trim(robot.robot_id, self.settings.max_episodes), "robot_cap")
        self._hold_budget()

    def _hold_budget(self) -> None:
        """Keep the finished files and the open ones' written bytes within the budget, the oldest deleted first."""
        pending = sum(e.writer.bytes for e in self.open.values())
        if self.store.total + pending <= self.settings.max_bytes:
            return
        self.metrics.record_deleted(self.store.make_room(self.settings.max_bytes - pending), "budget")
        if pending > self.settings.max_bytes:
            self._fail("budget", f"the open episodes ({pending} bytes) are over --record-max-gb "
                                 f"({self.settings.max_bytes} bytes)")  # fmt: skip

    def _close_idle(self) -> None:
        now = time.monotonic()
        for ep in [e for e in self.open.values() if now - e.last > self.settings.idle_s]:
            self._close(ep, "idle")

    def _close_all(self, reason: str) -> None:
        for ep in list(self.open.values()):
            try:
                self._close(ep, reason)
            except OSError as err:
                self._fail("disk", f"{type(err).__name__}: {err}")

    def _fail(self, reason: str, detail: str) -> None:
        """Stop recording every robot (the open episodes dropped): counted, logged, shown in the listing."""
        for ep in list(self.open.values()):
            ep.writer.abort()
        self.open.clear()
        if self.fault is None:
            self.metrics.record_error(reason)
            log.warning("recording stopped (%s): %s; serving goes on. POST /robots/{id}/record to record again",
                        reason, detail)  # fmt: skip
        self.fault = f"{reason}: {detail}"

    def describe(self, robot: Robot | None) -> dict[str, Any]:
        """Whether the robot records, and why the recorder stopped, if it did."""
        return {"recording": robot is not None and self.recording(robot), "fault": self.fault,
                "record_all": self.all}  # fmt: skip
