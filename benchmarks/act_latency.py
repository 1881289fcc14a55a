"""Act round trip over Zenoh on loopback: dmil-server against a raw Zenoh echo (the floor), side by side.

Two processes: the server (a real `dmil-server`, or the echo queryable), and this client process holding the
robots: one Zenoh session, one thread per robot, each sending an observation every 10 ms (100 Hz) and timing
the reply. A reply later than 10 ms, or none, is a deadline miss. Runs 1 and 8 robots, for `--seconds` each,
at the `cpu` preset's network size (the default bundle's) and at the paper's size. Bundles are exported through
the real code path with initialised weights (latency does not depend on their values).

The headline, measured first at the cpu size: the client a robot really runs, an `ActClient` holding the robot's
reply key (it signs every query and checks the signature of every reply; `signed_1`), beside an `ActClient` of
the same robot with `unsigned=True` (`unsigned_1`), the two alternating query by query at 100 Hz in one Zenoh
session (so that the machine's load falls on both alike), and their ratio. `benchmarks/act_signing.py` profiles
where the difference goes, piece by piece. The other rows use a bare Zenoh querier (no `ActClient`), as the echo
does, to compare the server with the echo.

One more at the cpu size, right after the plain one it is compared with: 8 robots while another robot adapts
(50 HI+LI steps on one 150-step demonstration) every 10 s through `POST /adapt` (`cpu_8_adapting`).

With `--record`, one more at the cpu size, right after cpu_8: 8 robots through one run of `--seconds` while their
recording (the flight recorder, POST /robots/{id}/record) is turned on and off for all of them every 2 s; each
query counts in the phase it was sent in (`cpu_8_record_on`, `cpu_8_record_off`; "record_on_over_off_p50" /
"_p99" their ratios, "record_episodes" the episodes written, "record_dropped" the frames the recorder dropped).

With `--poll-page HZ`, two more at the cpu size, each after the plain one it is compared with: 1 and 8
robots while a thread of this process polls the operator page's live feed (`GET /ui/live`, every robot's figures
and skill strip) at HZ, as an open page does (it polls at 2 Hz): `cpu_1_page`, `cpu_8_page`.

    python benchmarks/act_latency.py [--seconds 60] [--poll-page 2] [--record]

Last line: one JSON object with the figures; "ratio_p50" / "ratio_p99" are ours over the echo's (cpu size),
"miss_rate_8" our deadline-miss rate with 8 robots, "miss_rate_8_adapting" the same while adapting,
"signed_over_unsigned_p50" / "_p99" the headline's ratios, "ratio_p50_signed" the signed ActClient's p50 over the
echo's, "ratio_p50_over_forward" ours over the echo that also
runs the model's forward pass (`echo_forward_1`, right after the plain echo: what is left once the model's own
compute is paid, i.e. what serving adds: validation, signing, metrics). With `--poll-page`: "miss_rate_8_page" and
"ratio_p50_page" (cpu_1_page's p50 over the echo's), "page_over_plain_p50" (cpu_1_page over cpu_1), and each page
run's "page" figures (polls made, their mean and p99 in ms, failed polls).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
import warnings
from pathlib import Path

import numpy as np
from act_signing import round_trip  # this directory's: the signed and unsigned ActClient, interleaved

from dmil_deploy.client import ActClient, open_session
from dmil_deploy.protocol import act_key
from server.launch import ServerProcess, free_port

OBS_DIM, ACT_DIM, PERIOD, DEADLINE = 39, 4, 0.010, 0.010
RECORD_PHASE_S = 2.0  # --record: recording on, then off, for this long each, all through one run


def echo_server(endpoint: str, bundle: str) -> None:
    """A Zenoh queryable per robot that answers with act_dim float32 and a like-sized attachment (bench/echo), and
    one that first runs the bundle's policy on the observation (bench/echo-forward: the floor for this model)."""
    import zenoh

    from dmil_deploy.deploy.bundle import load_bundle
    from dmil_deploy.deploy.hierarchy_policy import meta_trained_policy

    policy = meta_trained_policy(load_bundle(bundle), "numpy")

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps([endpoint]))
    session = zenoh.open(cfg)
    reply = np.zeros(ACT_DIM, "<f4").tobytes()

    def on_query(q, forward: bool = False) -> None:
        seq = json.loads(q.attachment.to_bytes()).get("seq") if q.attachment is not None else None
        skill, payload = 0, reply
        if forward:
            action, skill = policy.act(np.frombuffer(q.payload.to_bytes(), "<f4"))
            payload = action.tobytes()
        att = {"seq": seq, "version": 0, "skill": int(skill), "compute_us": 0.0, "stopped": False}
        q.reply(q.key_expr, payload, attachment=json.dumps(att).encode())

    queryables = [session.declare_queryable(f"bench/echo/robots/r{i}/act", on_query) for i in range(8)]
    queryables.append(session.declare_queryable("bench/echo-forward/robots/r0/act", lambda q: on_query(q, True)))
    print("ready", flush=True)
    sys.stdin.read()  # until the parent closes our stdin
    for q in queryables:
        q.undeclare()
    session.close()


def drive(session, keys: list[str], seconds: float, states: np.ndarray, log: list | None = None) -> dict:
    """One thread per robot, a bare Zenoh querier each (every reply received, as in `ActClient`), paced at 100 Hz;
    returns latency percentiles and misses over all robots. `log`: also each query's (sent at, latency in us or
    None for a miss), appended from every robot's thread."""
    results: list[list[float]] = [[] for _ in keys]
    misses, sent = [0] * len(keys), [0] * len(keys)

    def robot(i: int) -> None:
        import zenoh

        querier = session.declare_querier(keys[i], timeout=DEADLINE, consolidation=zenoh.ConsolidationMode.NONE)
        next_t, seq, end = time.perf_counter(), 0, time.perf_counter() + seconds
        while next_t < end:
            seq += 1
            sent[i] += 1
            payload = states[seq % len(states)].astype("<f4").tobytes()
            t = time.perf_counter()
            ok = False
            for r in querier.get(payload=payload, attachment=json.dumps({"seq": seq}).encode()):
                meta = json.loads(r.ok.attachment.to_bytes()) if r.ok is not None else {}
                if meta.get("seq") == seq:
                    ok = len(r.ok.payload.to_bytes()) == 4 * ACT_DIM
                    break
            dt = time.perf_counter() - t
            if ok:
                results[i].append(dt * 1e6)
            if not ok or dt > DEADLINE:
                misses[i] += 1
            if log is not None:
                log.append((t, dt * 1e6 if ok and dt <= DEADLINE else None))
            next_t += PERIOD
            time.sleep(max(0.0, next_t - time.perf_counter()))
        querier.undeclare()

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(len(keys))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    lat = np.concatenate([np.array(r) for r in results]) if any(results) else np.array([np.nan])
    sent = (
        sum(len(r) for r in results)
        + sum(m for m in misses)
        - sum(int(np.sum(np.array(r) > DEADLINE * 1e6)) for r in results)
    )
    return {
        "p50_us": float(np.percentile(lat, 50)),
        "p99_us": float(np.percentile(lat, 99)),
        "max_us": float(np.max(lat)),
        "misses": int(sum(misses)),
        "queries": int(sent),
        "miss_rate": float(sum(misses) / max(sent, 1)),
    }


class PagePoller:
    """While inside: `GET /ui/live` every 1/hz seconds from a thread of this process, as an open operator page
    does (docs/status-page.md); counts the polls, their durations and failures."""

    def __init__(self, server: ServerProcess, hz: float) -> None:
        self.url, self.period = server.url + "/ui/live", 1.0 / hz
        self.durations_ms: list[float] = []
        self.failures = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run)

    def _run(self) -> None:
        import urllib.request

        next_t = time.perf_counter()
        while not self.stop.is_set():
            t = time.perf_counter()
            try:
                with urllib.request.urlopen(self.url, timeout=5) as answer:
                    answer.read()
                self.durations_ms.append((time.perf_counter() - t) * 1e3)
            except OSError:
                self.failures += 1
            next_t += self.period
            self.stop.wait(max(0.0, next_t - time.perf_counter()))

    def figures(self) -> dict:
        d = np.array(self.durations_ms) if self.durations_ms else np.array([np.nan])
        return {"polls": len(self.durations_ms), "mean_ms": float(np.mean(d)), "p99_ms": float(np.percentile(d, 99)),
                "failures": self.failures}  # fmt: skip

    def __enter__(self) -> PagePoller:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()


class Adapting:
    """While inside: one `POST /adapt` of robot "cpu-adapting" every `period_s` (a 150-step demonstration within
    the bundle's limits, 50 steps), from a thread of this process, as a second computer would."""

    def __init__(self, server: ServerProcess, states: np.ndarray, period_s: float) -> None:
        rng = np.random.default_rng(1)
        obs = np.clip(states[:150], -1, 1)
        self.demo = (obs, rng.uniform(-1, 1, (150, ACT_DIM)).astype(np.float32))
        self.server, self.period_s, self.count = server, period_s, 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run)

    def _run(self) -> None:
        while not self.stop.wait(self.period_s if self.count else 1.0):
            self.server.client.adapt("cpu-adapting", [self.demo], model="cpu", settings={"steps": 50, "seed": 0})
            self.count += 1

    def __enter__(self) -> Adapting:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()


def headline(session, reply_key: str, seconds: float) -> dict:
    """1 robot (cpu0, cpu size) through the client a robot runs, `ActClient` with the reply key, and the same client
    unsigned, alternating query by query at 100 Hz for `seconds` (`act_signing.round_trip`); printed at once."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # neither may warn: the unsigned one says that it is meant
        clients = {
            "signed": ActClient(session, "cpu0", reply_key=reply_key, spec_timeout=10.0),
            "unsigned": ActClient(session, "cpu0", unsigned=True, spec_timeout=10.0),
        }
    try:
        e2e = round_trip(clients, seconds)
    finally:
        for client in clients.values():
            client.close()
    s, u = e2e["signed"], e2e["unsigned"]
    print(
        f"1 robot ActClient, reply key (what a robot runs): p50 {s['p50_us']:7.0f} us  p99 {s['p99_us']:7.0f} us  "
        f"misses {s['misses']}/{s['queries']}  |  unsigned, interleaved: p50 {u['p50_us']:7.0f} us  "
        f"p99 {u['p99_us']:7.0f} us  misses {u['misses']}/{u['queries']}  |  signed/unsigned p50 "
        f"{s['p50_us'] / u['p50_us']:.3f}x  p99 {s['p99_us'] / u['p99_us']:.3f}x",
        flush=True,
    )
    for r in (s, u):
        r["miss_rate"] = r["misses"] / max(r["queries"], 1)
    return {
        "signed_1": s, "unsigned_1": u, "paired_1": e2e["paired"],
        "signed_over_unsigned_p50": s["p50_us"] / u["p50_us"], "signed_over_unsigned_p99": s["p99_us"] / u["p99_us"],
    }  # fmt: skip


def figures(latencies: list[float | None]) -> dict:
    """Percentiles and misses of a list of latencies (None: a miss)."""
    lat = np.array([x for x in latencies if x is not None] or [np.nan])
    misses = sum(x is None for x in latencies)
    return {"p50_us": float(np.percentile(lat, 50)), "p99_us": float(np.percentile(lat, 99)),
            "max_us": float(np.max(lat)), "misses": misses, "queries": len(latencies),
            "miss_rate": misses / max(len(latencies), 1)}  # fmt: skip


def recording_interleaved(server: ServerProcess, session, n: int, seconds: float, states: np.ndarray) -> dict:
    """n robots (cpu size) for `seconds`, their recording (POST /robots/{id}/record) turned on and off for all of
    them together every RECORD_PHASE_S, so that the machine's load falls on both alike; each query counts in the
    phase it was sent in. Returns the "on" and "off" figures, and what the recorder wrote and dropped."""
    robots = [f"cpu{i}" for i in range(n)]
    phases: list[tuple[float, bool]] = []
    stop = threading.Event()

    def switch() -> None:
        on = True
        while not stop.is_set():
            for robot in robots:
                server.client.record(robot, on)
            phases.append((time.perf_counter(), on))
            on = not on
            stop.wait(RECORD_PHASE_S)

    switcher = threading.Thread(target=switch)
    switcher.start()
    while not phases:
        time.sleep(0.01)
    log: list = []
    drive(session, [act_key(r) for r in robots], seconds, states, log)
    stop.set()
    switcher.join()
    for robot in robots:
        server.client.record(robot, False)
    split: dict[bool, list] = {True: [], False: []}
    starts = [t for t, _ in phases]
    for t, latency in log:
        k = int(np.searchsorted(starts, t, side="right")) - 1
        if k >= 0:
            split[phases[k][1]].append(latency)
    with urllib.request.urlopen(server.url + "/metrics") as r:
        dropped = re.search(r"^dmil_record_dropped_total (\S+)$", r.read().decode(), re.MULTILINE)
    return {f"cpu_{n}_record_on": figures(split[True]), f"cpu_{n}_record_off": figures(split[False]),
            "record_phases": len(phases), "record_episodes": sum(len(server.client.episodes(r)) for r in robots),
            "record_dropped": float(dropped[1]) if dropped else None}  # fmt: skip


def make_bundles(root: Path) -> list[str]:
    from dmil_deploy.algo.config import make_config
    from dmil_deploy.deploy.bundle import initialised_bundle
    from dmil_deploy.embodiments import SAWYER_METAWORLD

    return [
        f"{preset}={initialised_bundle(root / preset, make_config(preset), SAWYER_METAWORLD)}"
        for preset in ("cpu", "paper")
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0, help="per measurement (default: 60)")
    parser.add_argument(
        "--poll-page", type=float, default=None, metavar="HZ",
        help="also measure 1 and 8 robots while the operator page's live feed is polled at HZ (an open page: 2)",
    )  # fmt: skip
    parser.add_argument(
        "--record", action="store_true",
        help="also measure 8 robots with the flight recorder turned on and off every 2 s through one run",
    )  # fmt: skip
    parser.add_argument("--echo-server", nargs=2, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo_server:
        echo_server(*args.echo_server)
        return
    rng = np.random.default_rng(0)
    states = rng.standard_normal((1000, OBS_DIM)).astype(np.float32)
    out: dict = {"seconds": args.seconds, "period_ms": PERIOD * 1e3, "deadline_ms": DEADLINE * 1e3}
    page = args.poll_page
    if page is not None:
        out["poll_page_hz"] = page
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        bundles = make_bundles(tmp)
        echo_endpoint = f"tcp/127.0.0.1:{free_port()}"
        echo = subprocess.Popen(
            [sys.executable, __file__, "--echo-server", echo_endpoint, bundles[0].split("=", 1)[1]],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        assert echo.stdout.readline().strip() == "ready"
        server = ServerProcess(bundles, tmp / "state", token=None, extra=["--insecure"]).wait_ready()
        try:
            reply_keys = {}
            for preset in ("cpu", "paper"):
                for i in range(8):
                    reply_keys[f"{preset}{i}"] = server.client.register(f"{preset}{i}", preset)["reply_key"]
            session = open_session([server.zenoh_endpoint, echo_endpoint], mode="peer")
            time.sleep(1.0)
            out |= headline(session, reply_keys["cpu0"], args.seconds)
            for n in (1, 8):
                echo_r = drive(session, [f"bench/echo/robots/r{i}/act" for i in range(n)], args.seconds, states)
                out[f"echo_{n}"] = echo_r
                if n == 1:
                    out["echo_forward_1"] = drive(session, ["bench/echo-forward/robots/r0/act"], args.seconds, states)
                for preset in ("cpu", "paper"):
                    ours = drive(session, [act_key(f"{preset}{i}") for i in range(n)], args.seconds, states)
                    out[f"{preset}_{n}"] = ours
                    if preset == "cpu" and page is not None:  # after the plain run it is compared with
                        with PagePoller(server, page) as poller:
                            out[f"cpu_{n}_page"] = drive(session, [act_key(f"cpu{i}") for i in range(n)], args.seconds,
                                                         states)  # fmt: skip
                        out[f"cpu_{n}_page"]["page"] = poller.figures()
                    if preset == "cpu" and n == 8 and args.record:  # after the plain run, beside it
                        out |= recording_interleaved(server, session, 8, args.seconds, states)
                    if preset == "cpu" and n == 8:
                        with Adapting(server, states, period_s=10.0) as adapting:
                            robots = [act_key(f"cpu{i}") for i in range(8)]
                            out["cpu_8_adapting"] = drive(session, robots, args.seconds, states)
                        out["adaptations_during_cpu_8"] = adapting.count
                names = (
                    ("echo", "echo_forward", "cpu", "paper") if n == 1 else ("echo", "cpu", "cpu_8_adapting", "paper")
                )
                if page is not None:
                    names = (*names, f"cpu_{n}_page")
                if n == 8 and args.record:
                    names = (*names, "cpu_8_record_on", "cpu_8_record_off")
                for name in names:
                    r = out[name if name.endswith(("adapting", "page", "_on", "_off")) else f"{name}_{n}"]
                    polled = ""
                    if "page" in r:
                        p = r["page"]
                        polled = f"  ({p['polls']} polls at {page:g} Hz, mean {p['mean_ms']:.1f} ms, "
                        polled += f"{p['failures']} failed)"
                    print(
                        f"{n} robot(s) {name:<14} p50 {r['p50_us']:7.0f} us  p99 {r['p99_us']:7.0f} us  "
                        f"max {r['max_us']:7.0f} us  misses {r['misses']}/{r['queries']} ({r['miss_rate']:.4%})"
                        f"{polled}",
                        flush=True,
                    )
            session.close()
        finally:
            server.stop()
            echo.stdin.close()
            echo.wait(10)
    out["ratio_p50"] = out["cpu_1"]["p50_us"] / out["echo_1"]["p50_us"]
    out["ratio_p99"] = out["cpu_1"]["p99_us"] / out["echo_1"]["p99_us"]
    out["miss_rate_8"] = out["cpu_8"]["miss_rate"]
    out["ratio_p50_paper"] = out["paper_1"]["p50_us"] / out["echo_1"]["p50_us"]
    out["miss_rate_8_paper"] = out["paper_8"]["miss_rate"]
    out["miss_rate_8_adapting"] = out["cpu_8_adapting"]["miss_rate"]
    out["ratio_p50_signed"] = out["signed_1"]["p50_us"] / out["echo_1"]["p50_us"]
    out["ratio_p50_over_forward"] = out["cpu_1"]["p50_us"] / out["echo_forward_1"]["p50_us"]
    if args.record:
        on, off = out["cpu_8_record_on"], out["cpu_8_record_off"]
        out["record_on_over_off_p50"], out["record_on_over_off_p99"] = (
            on["p50_us"] / off["p50_us"], on["p99_us"] / off["p99_us"])  # fmt: skip
    if page is not None:
        out["miss_rate_8_page"] = out["cpu_8_page"]["miss_rate"]
        out["ratio_p50_page"] = out["cpu_1_page"]["p50_us"] / out["echo_1"]["p50_us"]
        out["page_over_plain_p50"] = out["cpu_1_page"]["p50_us"] / out["cpu_1"]["p50_us"]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
