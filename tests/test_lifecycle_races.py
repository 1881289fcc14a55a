"""Lifecycle operations of one robot (adapt, rollback, stop, resume, delete) sent at the same time never interleave
badly: each is answered with its documented status, and the state on disk matches what is served."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from server_harness import ServerProcess, http, post
from serving import (
    JSON,
    adapt_body,
    tiny_demo,
)  # fmt: skip

pytestmark = [pytest.mark.server, pytest.mark.sim]


def race(first, second, offset_s: float) -> tuple:
    out: list = [None, None]

    def run(i, fn, delay):
        time.sleep(delay)
        out[i] = fn()

    threads = [
        threading.Thread(target=run, args=(0, first, 0.0)),
        threading.Thread(target=run, args=(1, second, offset_s)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    return tuple(out)


def consistent(srv: ServerProcess, state: Path, robot_id: str) -> None:
    """What the server says about a robot is what its state directory holds."""
    status, got = http(srv, f"/robots/{robot_id}")
    got = json.loads(got)
    d = state / "robots" / robot_id
    if status == 404:
        assert not d.exists(), f"{robot_id} is deleted but {sorted(p.name for p in d.iterdir())} remain"
        return
    meta = json.loads((d / "robot.json").read_text())
    assert meta["version"] == got["version"] and meta["stopped"] == got["stopped"]
    assert meta["version"] == 0 or (d / f"v{meta['version']}.safetensors").is_file()


def test_lifecycle_operations_of_one_robot_never_interleave_badly(tiny_bundle, tmp_path) -> None:
    state = tmp_path / "s"
    srv = ServerProcess([tiny_bundle], state).wait_ready()
    obs, act = tiny_demo(1)
    slow = adapt_body("x", obs, act, settings={"steps": 300})
    rng = np.random.default_rng(0)
    try:
        srv.client.adapt("bystander", [tiny_demo(2)])
        for i in range(8):
            srv.client.adapt("x", [tiny_demo(3)])
            offset = float(rng.uniform(0, 0.018))
            rb, de = race(
                lambda: post(srv, "/robots/x/rollback", b'{"version": 1}', JSON)[0],
                lambda: post(srv, "/robots/x", None, None, method="DELETE")[0],
                offset,
            )
            assert rb in (200, 404, 409) and de in (200, 409), (rb, de)
            consistent(srv, state, "x")
            ad, de = race(
                lambda: post(srv, "/adapt", slow, JSON)[0],
                lambda: post(srv, "/robots/x", None, None, method="DELETE")[0],
                float(rng.uniform(0, 0.05)) if i % 2 else 0.3,
            )
            assert ad in (200, 404, 409) and de in (200, 404, 409), (ad, de)
            consistent(srv, state, "x")
            srv.client.register("x")
            ad, stop = race(
                lambda: post(srv, "/adapt", slow, JSON)[0],
                lambda: post(srv, "/robots/x/stop", b"", None)[0],
                float(rng.uniform(0, 0.05)),
            )
            assert (ad, stop) == (200, 200)
            consistent(srv, state, "x")
            assert srv.client.robot("x")["state"] == "stopped"
            srv.client.delete("x")
        srv.client.adapt("x", [tiny_demo(4)])
        srv.restart()
        robots = srv.client.robots()
        assert {r["robot_id"]: r["state"] for r in robots} == {"bystander": "serving", "x": "serving"}
    finally:
        srv.stop()
