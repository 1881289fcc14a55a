"""Act replies through a dmil-router while one of two servers stops (docs/deployment.md).

A router and two dmil-servers (Zenoh clients of the router, as docs/deployment.md runs them) on loopback; robot
"arm-a" is registered on server 1 and "arm-b" on server 2, each robot with a Zenoh client session of its own and
an `ActClient` that signs its queries and checks the replies (reply key), with the deadline as its timeout.
Both robots send paced queries; a third of the way through arm-b's `--queries`, server 1 is killed (SIGKILL: no
graceful shutdown). A miss is a query without a fresh reply within the deadline (100 ms).

    python benchmarks/fleet.py [--queries 1500] [--rate-hz 50]

Prints arm-b's reply latency (p50, p99, max) and misses before the kill and while server 1 is down, and how long
after the kill arm-a's client held (and why). Last line: one JSON object with the figures. Takes
queries / rate-hz seconds plus the start-ups (about 40 s by default).
"""

from __future__ import annotations

import argparse
import json
import secrets
import signal
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dmil_deploy.client import ActClient, open_session
from server.launch import RouterProcess, fleet_server

DEADLINE = 0.100
ROBOTS = ("arm-a", "arm-b")  # on server 1 and server 2


@dataclass
class Record:
    """One robot's queries: when each was sent (monotonic), its latency, and whether it was fresh."""

    sent: list[float] = field(default_factory=list)
    latency_us: list[float] = field(default_factory=list)
    fresh: list[bool] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)

    def add(self, sent: float, r) -> None:
        self.sent.append(sent)
        self.latency_us.append(r.latency_us)
        self.fresh.append(r.fresh)
        self.reasons.append(r.reason)

    def summary(self, start: float, end: float) -> dict:
        chosen = [i for i, t in enumerate(self.sent) if start <= t < end]
        lat = np.array([self.latency_us[i] for i in chosen if self.fresh[i]] or [np.nan])
        misses = sum(not self.fresh[i] for i in chosen)
        return {"queries": len(chosen), "misses": misses, "p50_us": float(np.percentile(lat, 50)),
                "p99_us": float(np.percentile(lat, 99)), "max_us": float(np.max(lat))}  # fmt: skip


def paced(client: ActClient, obs: np.ndarray, record: Record, count: int, period: float, stop: threading.Event):
    """`count` queries, one every `period` seconds (or fewer, when `stop` is set)."""
    next_t = time.monotonic()
    for _ in range(count):
        if stop.is_set():
            return
        record.add(time.monotonic(), client.act(obs))
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))


def make_bundle(root: Path) -> str:
    from dmil_deploy.algo.config import make_config
    from dmil_deploy.deploy.bundle import initialised_bundle
    from dmil_deploy.embodiments import SAWYER_METAWORLD

    return str(initialised_bundle(root / "cpu", make_config("cpu"), SAWYER_METAWORLD))  # latency, not skill


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--queries", type=int, default=1500, help="arm-b's queries (default: 1500)")
    parser.add_argument("--rate-hz", type=float, default=50.0, help="each robot's query rate (default: 50)")
    args = parser.parse_args()
    period, kill_at = 1.0 / args.rate_hz, args.queries // 3
    obs = np.random.default_rng(0).uniform(-1, 1, 39).astype(np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        bundle = make_bundle(root)
        router = RouterProcess(root)
        token = secrets.token_hex(16)
        servers = [fleet_server([bundle], root / name, router, name, token=token) for name in ("s1", "s2")]
        sessions, robot_a = [], None
        try:
            for s in servers:
                s.wait_ready()
            sessions = [open_session([router.endpoint]) for _ in ROBOTS]  # a robot computer each
            a, b = (ActClient(session, robot, timeout=DEADLINE, spec_timeout=10.0,
                              reply_key=server.client.register(robot)["reply_key"])
                    for server, robot, session in zip(servers, ROBOTS, sessions, strict=True))  # fmt: skip
            rec_a, rec_b, done = Record(), Record(), threading.Event()
            robot_a = threading.Thread(target=paced, args=(a, obs, rec_a, 10 * args.queries, period, done))
            robot_a.start()
            paced(b, obs, rec_b, kill_at, period, done)
            killed = time.monotonic()
            servers[0].stop(signal.SIGKILL)
            paced(b, obs, rec_b, args.queries - kill_at, period, done)
        finally:
            done.set()
            if robot_a is not None:
                robot_a.join()
            for s in sessions:
                s.close()
            for s in servers:
                s.stop()
            router.stop()
    held = next((i for i, t in enumerate(rec_a.sent) if t >= killed and not rec_a.fresh[i]), None)
    fresh_after = sum(f for t, f in zip(rec_a.sent, rec_a.fresh, strict=True) if t >= killed + 1.0)
    out = {
        "rate_hz": args.rate_hz, "deadline_ms": DEADLINE * 1e3,
        "arm_b_before_kill": rec_b.summary(0.0, killed), "arm_b_server1_down": rec_b.summary(killed, float("inf")),
        "arm_a_held_after_ms": None if held is None else round((rec_a.sent[held] - killed) * 1e3, 1),
        "arm_a_hold_reason": None if held is None else rec_a.reasons[held],
        "arm_a_fresh_1s_after_kill": fresh_after,
    }  # fmt: skip
    for name in ("arm_b_before_kill", "arm_b_server1_down"):
        r = out[name]
        print(f"{name:<20} p50 {r['p50_us']:7.0f} us  p99 {r['p99_us']:7.0f} us  max {r['max_us']:7.0f} us  "
              f"misses (> {DEADLINE * 1e3:.0f} ms or none) {r['misses']}/{r['queries']}")  # fmt: skip
    print(f"arm-a (server 1's robot) held {out['arm_a_held_after_ms']} ms after the kill ({out['arm_a_hold_reason']})"
          f"; fresh replies from 1 s after the kill on: {fresh_after}")  # fmt: skip
    print(json.dumps(out))


if __name__ == "__main__":
    main()
