"""The server's limits hold: body size, unpacked uploads (zip bombs), demonstration length, and the server's memory
while it refuses them."""

from __future__ import annotations

import io
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest
import server_harness
from server_harness import multipart, post
from serving import (
    ACROSS_RESTART,
    adapt_body,
    assert_unchanged,
    snapshot,
    tiny_demo,
)  # fmt: skip

from dmil_deploy.client import open_session

pytestmark = [pytest.mark.server, pytest.mark.sim]


def zip_bomb(unpacked: int) -> bytes:
    """An .npz whose observations member inflates to `unpacked` bytes of zeros (a few MB on the wire)."""
    buf = io.BytesIO()
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f4", "fortran_order": False, "shape": (unpacked // 156, 39)}
    )
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z, z.open("observations.npy", "w", force_zip64=True) as f:
        f.write(header.getvalue())
        zeros = bytes(2**24)
        for _ in range(unpacked // len(zeros)):
            f.write(zeros)
    with zipfile.ZipFile(buf, "a") as z:
        z.writestr("actions.npy", b"")
    return buf.getvalue()


def peak_rss_mb(pid: int) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"VmHWM:\s+(\d+) kB", status)[1]) / 1024


def test_limits_hold(tiny_server, mw_server) -> None:
    mw_server.client.register("arm-limits", model="metaworld-ml45")  # a robot the restart must serve again
    port = tiny_server.http_port
    body = adapt_body("bystander", *tiny_demo(6))
    session = open_session([tiny_server.zenoh_endpoint])
    before = snapshot(session, "bystander", np.zeros(3, np.float32))
    # a body shorter than its Content-Length: answered once the idle timeout (1 s here) passes
    status, got, waited = server_harness.raw_http(port, server_harness.request_head(str(len(body) + 500)), [body])
    assert (status, got["error"]) == (408, "body_timeout") and waited < 5 and "of the" in got["detail"]
    # a huge declared length: answered at once, before any of the body is sent
    status, got, waited = server_harness.raw_http(port, server_harness.request_head("100000000000"), [])
    assert (status, got["error"]) == (413, "too_large") and waited < 2
    # chunked bodies count against the limit too (1 MiB here)
    chunk = b"x" * 65536
    chunks = [f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n"] * 20  # 1.25 MiB
    status, got, _ = server_harness.raw_http(
        port, server_harness.request_head(None, "multipart/form-data; boundary=b", chunked=True), chunks
    )
    assert (status, got["error"]) == (413, "too_large")
    # an id with a final newline is not an id
    status, got = post(tiny_server, "/robots/x%0A", b"", None, method="PUT")
    assert (status, got["error"]) == (422, "bad_robot_id")
    assert_unchanged(session, "bystander", np.zeros(3, np.float32), before)
    session.close()
    # a zip bomb (2.2 GB of zeros in a few MB) against the default 64 MiB limit: refused before it is inflated
    bomb, ctype = multipart({"robot_id": "bomb"}, "demo.npz", zip_bomb(2_200_000_000))
    assert len(bomb) < 16 * 2**20
    status, got = post(mw_server, "/adapt", bomb, ctype)
    assert (status, got["error"]) == (413, "too_large") and "unpacks to" in got["detail"]
    assert peak_rss_mb(mw_server.proc.pid) < 1024
    # and both servers restart serving their robots as they were
    tiny_server.restart()
    session = open_session([tiny_server.zenoh_endpoint])
    assert_unchanged(session, "bystander", np.zeros(3, np.float32), before, ACROSS_RESTART)
    session.close()
    mw_server.restart()
    assert mw_server.client.robots() and all(r["state"] != "failed" for r in mw_server.client.robots())
