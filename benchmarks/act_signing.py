"""Where the signed act path's time goes: signed and unsigned side by side, interleaved, in one run.

Three measurements, each alternating signed and unsigned so that the machine's load falls on both alike:

1. **Pieces, warm**: each piece of the act path's protocol work in a tight loop (`--rounds` rounds; in each round
   the signed piece, then the unsigned one, each timed on its own; the order swapped every round):
   - `client query`: the query's attachment, by the `ActClient`'s own `_attachment` (signed: the query's mac,
     the nonce and the budget; unsigned: the nonce and the budget);
   - `server parse+verify`: `parse_attachment` of that attachment and, signed, the `verify` that a server in the
     protected reads mode (`--reads robots`) runs (`ZenohServer._check_reader`); an open server only parses;
   - `server reply`: `act_reply_mac` and `reply_attachment`, as `ZenohServer._on_act` builds every reply (it
     signs every reply, for both clients: the two rows are the same work);
   - `client reply`: `parse_attachment` of the reply's attachment and the `ActClient`'s own `_signed` (signed:
     the reply's mac checked; unsigned: nothing to check).
2. **Pieces, paced**: the same pieces, one round per 10 ms tick (as a robot at 100 Hz runs them: caches cool down
   between ticks), signed and unsigned alternating tick by tick.
3. **Round trip**: a real `dmil-server` on 127.0.0.1 (cpu preset size, initialised weights), the same two
   `ActClient`s of one robot in one Zenoh session, one with the robot's reply key (what a robot runs) and one
   `unsigned=True`, alternating query by query at 100 Hz (`--seconds`). The server's own time per reply
   (`compute_us`: from the query's arrival to just before the reply, the reply's mac included) is reported beside
   it.

    python benchmarks/act_signing.py [--seconds 20] [--rounds 20000] [--paced-seconds 10]
    python benchmarks/act_signing.py --same unsigned      # two equal clients: how far apart the method measures them

Last line: one JSON object with every figure; "e2e_ratio_p50" / "e2e_ratio_p99" are the signed client's round
trip over the unsigned one's, and e2e "paired" the median (and mean) of signed minus unsigned over each pair of
consecutive queries where both were answered in time.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from dmil_deploy.protocol import act_reply_mac, parse_attachment, reply_attachment, verify

OBS_DIM, ACT_DIM, PERIOD = 39, 4, 0.010
PIECES = ("client query", "server parse+verify", "server reply", "client reply")


def pieces(client, key: str, seq: int, obs: bytes, action: bytes) -> tuple[int, int, int, int]:
    """One act's protocol work, piece by piece (ns each): the client's through `client`'s own methods, the server's
    through the protocol functions `ZenohServer._check_reader` and `_on_act` call, with the robot's reply `key`."""
    clock, robot_id, signed = time.perf_counter_ns, client.robot_id, client.reply_key is not None
    t = clock()
    query = client._attachment("act-query", seq, obs, client.timeout * 1e6)
    t1 = clock()
    meta = parse_attachment(query)
    if signed and not verify(meta.get("mac"), key, "act-query", robot_id, meta.get("nonce"), meta.get("seq"), obs):
        raise RuntimeError("the query's mac does not verify")
    t2 = clock()
    mac = act_reply_mac(key, robot_id, meta.get("nonce"), meta.get("seq"), 3, 1, False, action)
    reply = reply_attachment(meta.get("seq"), 3, 1, 123.4, False, mac)
    t3 = clock()
    got = parse_attachment(reply)
    if not client._signed(got, "act-reply", seq, got.get("version"), got.get("skill"), got.get("stopped"), action):
        raise RuntimeError("the reply's mac does not verify")
    t4 = clock()
    return t1 - t, t2 - t1, t3 - t2, t4 - t3


def profile_pieces(clients: dict, key: str, rounds: int, pace: float | None) -> dict:
    """Per piece, signed and unsigned: p50 and p99 in microseconds over `rounds` rounds (`pace`: one round per
    `pace` seconds, alternating signed and unsigned round by round; None: back to back, both in every round, the
    order swapped every round)."""
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((256, OBS_DIM)).astype("<f4")
    actions = rng.uniform(-1, 1, (256, ACT_DIM)).astype("<f4")
    times: dict[str, list] = {"signed": [], "unsigned": []}
    next_t = time.perf_counter()
    for r in range(rounds):
        args = (key, 10**6 + r, obs[r % 256].tobytes(), actions[r % 256].tobytes())
        if pace is None:
            for name in ("signed", "unsigned") if r % 2 == 0 else ("unsigned", "signed"):
                times[name].append(pieces(clients[name], *args))
        else:
            name = "signed" if r % 2 == 0 else "unsigned"
            times[name].append(pieces(clients[name], *args))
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


class Served:
    """While inside: a real dmil-server on 127.0.0.1 (cpu preset size, initialised weights) serving robot "cpu0",
    and two ActClients of it in one Zenoh session, `clients["signed"]` and `clients["unsigned"]` (by default the
    first with the robot's reply key, the second `unsigned=True`; `kinds` may name one kind twice)."""

    def __init__(self, kinds: tuple[str, str] = ("signed", "unsigned")) -> None:
        self.kinds = kinds

    def __enter__(self) -> Served:
        from dmil_deploy.algo.config import make_config
        from dmil_deploy.client import ActClient, open_session
        from dmil_deploy.deploy.bundle import initialised_bundle
        from dmil_deploy.embodiments import SAWYER_METAWORLD
        from server.launch import ServerProcess

        self.tmp = tempfile.TemporaryDirectory()
        tmp = Path(self.tmp.name)
        bundle = initialised_bundle(tmp / "cpu", make_config("cpu"), SAWYER_METAWORLD)
        self.server = ServerProcess([f"cpu={bundle}"], tmp / "state", token=None, extra=["--insecure"]).wait_ready()
        self.key = self.server.client.register("cpu0", "cpu")["reply_key"]
        self.session = open_session([self.server.zenoh_endpoint], mode="peer")
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # neither client may warn: the unsigned one says it is meant
            self.clients = {
                name: ActClient(self.session, "cpu0", reply_key=self.key, spec_timeout=10.0)
                if kind == "signed"
                else ActClient(self.session, "cpu0", unsigned=True, spec_timeout=10.0)
                for name, kind in zip(("signed", "unsigned"), self.kinds, strict=True)
            }
        return self

    def __exit__(self, *exc) -> None:
        for client in self.clients.values():
            client.close()
        self.session.close()
        self.server.stop()
        self.tmp.cleanup()


def round_trip(clients: dict, seconds: float) -> dict:
    """The two clients' `act` alternating query by query at 100 Hz for `seconds` (after 20 uncounted each)."""
    rng = np.random.default_rng(0)
    states = rng.standard_normal((1000, OBS_DIM)).astype(np.float32)
    for client in clients.values():
        for i in range(20):
            client.act(states[i])
        client.stats.latencies_us.clear()
        client.stats.forged = 0
    compute: dict[str, list] = {name: [] for name in clients}
    misses, sent = dict.fromkeys(clients, 0), dict.fromkeys(clients, 0)
    pairs, last = [], None  # (signed, unsigned) latencies of each tick pair where both were fresh
    next_t, end, tick = time.perf_counter(), time.perf_counter() + seconds, 0
    while next_t < end:
        name = "signed" if tick % 2 == 0 else "unsigned"
        result = clients[name].act(states[tick % len(states)])
        sent[name] += 1
        if result.fresh:
            compute[name].append(result.compute_us)
        else:
            misses[name] += 1
        if name == "signed":
            last = result.latency_us if result.fresh else None
        elif result.fresh and last is not None:
            pairs.append(last - result.latency_us)
        tick += 1
        next_t += PERIOD
        time.sleep(max(0.0, next_t - time.perf_counter()))
    out = {}
    for name, client in clients.items():
        lat = np.array(client.stats.latencies_us or [np.nan])
        out[name] = {
            "p50_us": float(np.percentile(lat, 50)), "p99_us": float(np.percentile(lat, 99)),
            "max_us": float(np.max(lat)), "misses": misses[name], "queries": sent[name], "forged": client.stats.forged,
            "server_compute_p50_us": float(np.percentile(compute[name] or [np.nan], 50)),
            "server_compute_p99_us": float(np.percentile(compute[name] or [np.nan], 99)),
        }  # fmt: skip
    diffs = np.array(pairs or [np.nan])
    out["paired"] = {"pairs": len(pairs), "median_diff_us": float(np.median(diffs)),
                     "mean_diff_us": float(np.mean(diffs))}  # fmt: skip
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
        with Served((args.same, args.same)) as served:
            e2e = round_trip(served.clients, args.seconds)
        a, b = e2e["signed"], e2e["unsigned"]
        ratio = a["p50_us"] / b["p50_us"]
        print(f"two {args.same} clients: p50 {a['p50_us']:.0f} / {b['p50_us']:.0f} us ({ratio:.3f}x), "
              f"p99 {a['p99_us']:.0f} / {b['p99_us']:.0f} us, first minus second, query by query: median "
              f"{e2e['paired']['median_diff_us']:+.0f} us")  # fmt: skip
        print(json.dumps({"same": args.same, "e2e": e2e}))
        return
    out: dict = {"seconds": args.seconds, "rounds": args.rounds, "paced_seconds": args.paced_seconds}
    with Served() as served:
        out["warm"] = profile_pieces(served.clients, served.key, args.rounds, None)
        show_pieces(f"pieces, warm ({args.rounds} rounds back to back)", out["warm"])
        out["paced"] = profile_pieces(served.clients, served.key, int(args.paced_seconds / PERIOD), PERIOD)
        show_pieces(f"pieces, paced (one round per {PERIOD * 1e3:g} ms, alternating)", out["paced"])
        out["e2e"] = e2e = round_trip(served.clients, args.seconds)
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
    print(f"  signed / unsigned: p50 {out['e2e_ratio_p50']:.3f}x  p99 {out['e2e_ratio_p99']:.3f}x; signed minus "
          f"unsigned, query by query: median {e2e['paired']['median_diff_us']:+.0f} us over "
          f"{e2e['paired']['pairs']} pairs", flush=True)  # fmt: skip
    print(json.dumps(out))


if __name__ == "__main__":
    main()
