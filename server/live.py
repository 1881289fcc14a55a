"""What the operator page (server/ui.py) shows of a robot while it runs: its last acts (when, compute time, skill,
version), the stale queries dropped, its errors by code. Bounded per robot, and cheap where it is written: the act
path appends one tuple to a bounded deque (atomic under the GIL, no lock); drops and errors, rare, take a small lock
of the robot's own. Rates, percentiles and the skill strip are computed when the page reads them (`figures`).
Latency as the robot sees it stays on the robot's side (`ActClient.stats`)."""

from __future__ import annotations

import bisect
import threading
import time
from collections import deque
from typing import Any

ACT_RING = 1024  # acts kept per robot: the compute-time percentiles and the act rate come from these
STRIP = 400  # the skill strip: the skill of each of the robot's last STRIP acts
RATE_WINDOW_S = 5.0  # the act rate is over this many seconds (or the ring, if it covers less)
DETAIL_CHARS = 300  # an error's detail as kept (the page shows it as text)


class RobotLive:
    """One robot's live figures (one per Robot object: a robot deleted and registered again starts afresh)."""

    def __init__(self, acts: int = ACT_RING) -> None:
        self.acts: deque[tuple[float, float, int, int]] = deque(maxlen=acts)  # (perf_counter, compute_us, skill, ver)
        self.lock = threading.Lock()  # dropped and errors
        self.dropped = 0
        self.last_drop: float | None = None  # time.time()
        self.errors: dict[str, list] = {}  # code -> [count, last time.time(), last detail, where]

    # -- written by the act path (server/zenoh_io.py) and the adaptation (server/service.py)
    def act(self, started: float, compute_us: float, skill: int, version: int) -> None:
        """One answered act query; `started` is its time.perf_counter() on arrival."""
        self.acts.append((started, compute_us, skill, version))

    def drop(self) -> None:
        with self.lock:
            self.dropped += 1
            self.last_drop = time.time()

    def error(self, code: str, detail: str, where: str) -> None:
        """An error answered about this robot: `where` is act, spec or adapt. Codes are a fixed set, so the dict
        stays small."""
        with self.lock:
            entry = self.errors.get(code)
            if entry is None:
                entry = self.errors[code] = [0, 0.0, "", where]
            entry[0] += 1
            entry[1], entry[2], entry[3] = time.time(), str(detail)[:DETAIL_CHARS], where

    # -- read by the page's live feed
    def figures(self, strip: int = STRIP) -> dict[str, Any]:
        """Act rate, compute-time percentiles over the ring, the last `strip` skills (with where the served version
        changed), drops and errors."""
        acts = list(self.acts.copy())  # one C-level copy: consistent while the act path appends
        now, wall = time.perf_counter(), time.time()
        with self.lock:
            errors = {code: {"count": n, "last": at, "detail": detail, "where": where}
                      for code, (n, at, detail, where) in self.errors.items()}  # fmt: skip
            dropped, last_drop = self.dropped, self.last_drop
        out: dict[str, Any] = {
            "acts_kept": len(acts), "rate_hz": 0.0, "compute_us": None, "last_act_s_ago": None,
            "skills": [], "versions": [], "dropped": dropped, "last_drop": last_drop, "errors": errors, "now": wall,
        }  # fmt: skip
        if not acts:
            return out
        started, compute, skills, versions = zip(*acts, strict=True)
        recent = len(started) - bisect.bisect_left(started, now - RATE_WINDOW_S)
        # over the window, or over the time since the oldest act kept when that is shorter (a robot that started
        # acting within the window, or a ring that covers less), at least a second
        out["rate_hz"] = recent / max(1.0, min(RATE_WINDOW_S, now - started[0]))
        ordered = sorted(compute)
        out["compute_us"] = {"p50": percentile(ordered, 50), "p99": percentile(ordered, 99), "max": ordered[-1],
                             "n": len(ordered)}  # fmt: skip
        out["last_act_s_ago"] = max(0.0, now - started[-1])
        out["skills"] = list(skills[-strip:])
        tail = versions[-strip:]
        if len(set(tail)) == 1:
            out["versions"] = [[0, tail[0]]]
        else:  # where each version starts
            out["versions"] = [[i, v] for i, v in enumerate(tail) if i == 0 or v != tail[i - 1]]
        return out


def percentile(ordered: list[float], q: float) -> float:
    """The q-th percentile of sorted values, interpolated linearly (numpy's default)."""
    pos = (len(ordered) - 1) * q / 100
    low = int(pos)
    high = min(low + 1, len(ordered) - 1)
    return float(ordered[low] + (ordered[high] - ordered[low]) * (pos - low))
