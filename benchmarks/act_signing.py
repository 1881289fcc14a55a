"""Where the signed act path's time goes: signed and unsigned side by side, interleaved, in one run.

Three measurements, each alternating signed and unsigned so that the machine's load falls on both alike:

1. **Pieces, warm**: each piece of the act path's protocol work in a tight loop (`--rounds` rounds; in each round
   the signed piece, then the unsigned one, each timed on its own):
   - `client query`: the query's attachment as `ActClient._attachment` builds it (signed: `query_mac`, then
     `query_attachment` with the nonce, the mac and the budget; unsigned: `query_attachment` with the nonce and
     the budget);
   - `server parse+verify`: `parse_attachment` of that attachment and, signed, the `verify` that a server in the
     protected reads mode (`--reads robots`) runs (`ZenohServer._check_reader`); an open server only parses;
   - `server reply`: `act_reply_mac` and `reply_attachment`, as `ZenohServer._on_act` builds every reply (it
     signs every reply, for both clients: the two rows are the same work);
   - `client reply`: `parse_attachment` of the reply's attachment and, signed, the `verify` of `ActClient._signed`.
2. **Pieces, paced**: the same pieces, one round per 10 ms tick (as a robot at 100 Hz runs them: caches cool down
   between ticks), signed and unsigned alternating tick by tick.
3. **Round trip**: a real `dmil-server` on 127.0.0.1 (cpu preset size, initialised weights), two real `ActClient`s
   of one robot in one Zenoh session, one with the robot's reply key (what a robot runs) and one `unsigned=True`,
   alternating query by query at 100 Hz (`--seconds`). The server's own time per reply (`compute_us`, which it
   measures from the query's arrival to just before the reply, the reply's mac included) is reported beside it.

    python benchmarks/act_signing.py [--seconds 20] [--rounds 20000] [--paced-seconds 10]

Last line: one JSON object with every figure; "e2e_ratio_p50" / "e2e_ratio_p99" are the signed client's round
trip over the unsigned one's.
"""

from __future__ import annotations

import argparse
import json
import secrets
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from dmil_deploy.protocol import (
    act_reply_mac,
    new_reply_key,
    parse_attachment,
    query_attachment,
    query_mac,
    reply_attachment,
    verify,
)

OBS_DIM, ACT_DIM, PERIOD = 39, 4, 0.010
PIECES = ("client query", "server parse+verify", "server reply", "client reply")


def pieces(key: str | None, robot_id: str, nonce: str, seq: int, obs: bytes, action: bytes, budget_us: float):
    """One act's protocol work, piece by piece, as the client and the server do it; yields (piece, ns)."""
    clock = time.perf_counter_ns
    t = clock()
    if key is None:
        query = query_attachment(seq, nonce, budget_us=budget_us)
    else:
        query = query_attachment(seq, nonce, query_mac(key, "act-query", robot_id, nonce, seq, obs), budget_us)
    t1 = clock()
    meta = parse_attachment(query)
    if key is not None and not verify(meta.get("mac"), key, "act-query", robot_id, nonce, meta.get("seq"), obs):
        raise RuntimeError("the query's mac does not verify")
    t2 = clock()
    server_key = key or SERVER_KEY  # the server signs every reply with the robot's key, signed client or not
    mac = act_reply_mac(server_key, robot_id, meta.get("nonce"), meta.get("seq"), 3, 1, False, action)
    reply = reply_attachment(meta.get("seq"), 3, 1, 123.4, False, mac)
    t3 = clock()
    got = parse_attachment(reply)
    if key is not None:
        signed = (nonce, seq, got.get("version"), got.get("skill"), got.get("stopped"), action)
        if not verify(got.get("mac"), key, "act-reply", robot_id, *signed):
            raise RuntimeError("the reply's mac does not verify")
    t4 = clock()
    return t1 - t, t2 - t1, t3 - t2, t4 - t3


SERVER_KEY = new_reply_key()


def profile_pieces(rounds: int, pace: float | None) -> dict:
    """Per piece, signed and unsigned: p50 and p99 in microseconds over `rounds` rounds (`pace`: one round per
    `pace` seconds, alternating signed and unsigned round by round; None: back to back, both in every round)."""
    key, robot_id, nonce = new_reply_key(), "cpu0", secrets.token_hex(8)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((256, OBS_DIM)).astype("<f4")
    actions = rng.uniform(-1, 1, (256, ACT_DIM)).astype("<f4")
    times = {"signed": [], "unsigned": []}
    next_t = time.perf_counter()
    for r in range(rounds):
        args = (robot_id, nonce, r + 1, obs[r % 256].tobytes(), actions[r % 256].tobytes(), 10000.0)
        if pace is None:
            order = ("signed", "unsigned") if r % 2 == 0 else ("unsigned", "signed")
            for name in order:
                times[name].append(pieces(key if name == "signed" else None, *args))
        else:
            name = "signed" if r % 2 == 0 else "unsigned"
            times[name].append(pieces(key if name == "signed" else None, *args))
            next_t += pace
            time.sleep(max(0.0, next_t - time.perf_counter()))
    out: dict = {}
    for name, rows in times.items():
        a = np.array(rows, dtype=np.float64) / 1e3
        out[name] = {
            piece: {"p50_us": float(np.percentile(a[:, i], 50)), "p99_us": float(np.percentile(a[:, i], 99))}
            for i, piece in enumerate(PIECES)
        }
        total = a.sum(axis=1)
        out[name]["total"] = {"p50_us": float(np.percentile(total, 50)), "p99_us": float(np.percentile(total, 99))}
    return out


def round_trip(seconds: float, kinds: tuple[str, str] = ("signed", "unsigned")) -> dict:
    """A real dmil-server and two ActClients of one robot (by default one signed, one unsigned; `kinds` may name
    the same kind twice, a check of the comparison itself) alternating query by query at 100 Hz; figures keyed by
    "signed" and "unsigned" (the first and second client)."""
    from dmil_deploy.algo.config import make_config
    from dmil_deploy.client import ActClient, open_session
    from dmil_deploy.deploy.bundle import initialised_bundle
    from dmil_deploy.embodiments import SAWYER_METAWORLD
    from server.launch import ServerProcess

    rng = np.random.default_rng(0)
    states = rng.standard_normal((1000, OBS_DIM)).astype(np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        bundle = initialised_bundle(tmp / "cpu", make_config("cpu"), SAWYER_METAWORLD)
        server = ServerProcess([f"cpu={bundle}"], tmp / "state", token=None, extra=["--insecure"]).wait_ready()
        try:
            key = server.client.register("cpu0", "cpu")["reply_key"]
            session = open_session([server.zenoh_endpoint], mode="peer")
            with warnings.catch_warnings():
                warnings.simplefilter("error")  # neither client may warn: the unsigned one says so
                clients = {
                    name: ActClient(session, "cpu0", reply_key=key, spec_timeout=10.0)
                    if kind == "signed"
                    else ActClient(session, "cpu0", unsigned=True, spec_timeout=10.0)
                    for name, kind in zip(("signed", "unsigned"), kinds, strict=True)
                }
            for client in clients.values():  # warm-up, not counted
                for i in range(20):
                    client.act(states[i])
                client.stats.latencies_us.clear()
            compute = {name: [] for name in clients}
            misses = {name: 0 for name in clients}
            sent = {name: 0 for name in clients}
            next_t, end, tick = time.perf_counter(), time.perf_counter() + seconds, 0
            while next_t < end:
                name = "signed" if tick % 2 == 0 else "unsigned"
                result = clients[name].act(states[tick % len(states)])
                sent[name] += 1
                if result.fresh:
                    compute[name].append(result.compute_us)
                else:
                    misses[name] += 1
                tick += 1
                next_t += PERIOD
                time.sleep(max(0.0, next_t - time.perf_counter()))
            out = {}
            for name, client in clients.items():
                lat = np.array(client.stats.latencies_us or [np.nan])
                out[name] = {
                    "p50_us": float(np.percentile(lat, 50)), "p99_us": float(np.percentile(lat, 99)),
                    "max_us": float(np.max(lat)), "misses": misses[name], "queries": sent[name],
                    "forged": client.stats.forged,
                    "server_compute_p50_us": float(np.percentile(compute[name] or [np.nan], 50)),
                    "server_compute_p99_us": float(np.percentile(compute[name] or [np.nan], 99)),
                }  # fmt: skip
                client.close()
            session.close()
        finally:
            server.stop()
    return out


def show_pieces(title: str, figures: dict) -> None:
    print(f"\n{title}: p50 / p99 in us, signed | unsigned | signed/unsigned (p50)")
    for piece in (*PIECES, "total"):
        s, u = figures["signed"][piece], figures["unsigned"][piece]
        print(
            f"  {piece:<20} {s['p50_us']:7.1f} / {s['p99_us']:7.1f}  | {u['p50_us']:7.1f} / {u['p99_us']:7.1f}  "
            f"| {s['p50_us'] / u['p50_us']:5.2f}x  (+{s['p50_us'] - u['p50_us']:.1f} us)",
            flush=True,
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=20.0, help="round trip, both clients together (default: 20)")
    parser.add_argument("--rounds", type=int, default=20000, help="warm piece rounds (default: 20000)")
    parser.add_argument("--paced-seconds", type=float, default=10.0, help="paced piece rounds (default: 10)")
    parser.add_argument(
        "--same", choices=["signed", "unsigned"], default=None,
        help="round trip only, with two clients of this one kind: how far apart two equal clients measure",
    )  # fmt: skip
    args = parser.parse_args()
    if args.same:
        e2e = round_trip(args.seconds, (args.same, args.same))
        a, b = e2e["signed"], e2e["unsigned"]
        ratio = a["p50_us"] / b["p50_us"]
        print(f"two {args.same} clients: p50 {a['p50_us']:.0f} / {b['p50_us']:.0f} us ({ratio:.3f}x), "
              f"p99 {a['p99_us']:.0f} / {b['p99_us']:.0f} us")  # fmt: skip
        print(json.dumps({"same": args.same, "e2e": e2e}))
        return
    out: dict = {"seconds": args.seconds, "rounds": args.rounds, "paced_seconds": args.paced_seconds}
    out["warm"] = profile_pieces(args.rounds, None)
    show_pieces(f"pieces, warm ({args.rounds} rounds back to back)", out["warm"])
    out["paced"] = profile_pieces(int(args.paced_seconds / PERIOD), PERIOD)
    show_pieces(f"pieces, paced (one round per {PERIOD * 1e3:g} ms, alternating)", out["paced"])
    out["e2e"] = e2e = round_trip(args.seconds)
    print(f"\nround trip through dmil-server on 127.0.0.1, ActClient, alternating at {1 / PERIOD:g} Hz:")
    for name in ("signed", "unsigned"):
        r = e2e[name]
        print(
            f"  {name:<9} p50 {r['p50_us']:7.0f} us  p99 {r['p99_us']:7.0f} us  max {r['max_us']:7.0f} us  "
            f"misses {r['misses']}/{r['queries']}  forged {r['forged']}  server compute p50 "
            f"{r['server_compute_p50_us']:5.0f} us  p99 {r['server_compute_p99_us']:5.0f} us",
            flush=True,
        )
    out["e2e_ratio_p50"] = e2e["signed"]["p50_us"] / e2e["unsigned"]["p50_us"]
    out["e2e_ratio_p99"] = e2e["signed"]["p99_us"] / e2e["unsigned"]["p99_us"]
    print(f"  signed / unsigned: p50 {out['e2e_ratio_p50']:.3f}x  p99 {out['e2e_ratio_p99']:.3f}x", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
