"""What the tests share: the suite's thread setting, waits for a condition, the package's server launcher
(server/launch.py) with the suite's defaults, and requests written by hand (raw Zenoh queries, raw HTTP)."""

from __future__ import annotations

import io
import json
import os
import re
import socket
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np

from server import launch
from server.launch import RouterProcess, child_env

TOKEN = "test-token-123"


def suite_threads() -> int:
    """The suite's one thread setting, `DMIL_TEST_THREADS` (default 1): torch's threads in pytest, OMP_NUM_THREADS of
    every process a test starts, and each test server's --adapt-threads. CI runs the tests marked `outcome` a second
    time at 2, so no test depends on the order of float sums that a thread count decides."""
    raw = os.environ.get("DMIL_TEST_THREADS", "1")
    if not raw.isdigit() or int(raw) < 1:
        raise ValueError(f"DMIL_TEST_THREADS must be a positive integer (got {raw!r})")
    return int(raw)


SUITE_THREADS = suite_threads()


def wait_until(condition, timeout: float = 10.0, interval: float = 0.02) -> bool:
    """Poll `condition` until it holds (True) or `timeout` seconds pass (False): a test waits for what it needs to
    have happened, never for a fixed time."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(interval)
    return True


def servers_seen(session, timeout: float = 0.5) -> list[str]:
    """The dmil servers whose liveliness tokens this Zenoh session sees (a query to the network: a round trip that
    leaves after everything the session declared before it)."""
    return [str(r.ok.key_expr) for r in session.liveliness().get("dmil/@v1/servers/**", timeout=timeout) if r.ok]


def connected(session, timeout: float = 10.0) -> bool:
    """Whether `session` connects to a router or peer within `timeout`, and a round trip through it (a liveliness
    query, sent after the session's earlier declarations on the same link) has come back."""
    linked = wait_until(lambda: bool(list(session.info.routers_zid()) or list(session.info.peers_zid())), timeout)
    servers_seen(session)
    return linked


def repo_env() -> dict[str, str]:
    """The environment of a process a test starts: the suite's thread count, this checkout's packages first."""
    return child_env(SUITE_THREADS)


class ServerProcess(launch.ServerProcess):
    """The package's launcher with the suite's defaults: the test token and the suite's thread count."""

    def __init__(self, bundles: list[str], state_dir: Path, extra: list[str] | None = None,
                 token: str | None = TOKEN, zenoh_port: int | None = None) -> None:  # fmt: skip
        super().__init__(bundles, state_dir, extra, token, zenoh_port, threads=SUITE_THREADS)


def fleet_server(bundles: list[str], state_dir: Path, router: RouterProcess, server_id: str) -> launch.ServerProcess:
    """The package's fleet server (a Zenoh client of the router, named `server_id`) with the suite's defaults."""
    return launch.fleet_server(bundles, state_dir, router, server_id, token=TOKEN, threads=SUITE_THREADS)


# ---------------------------------------------------------------------------------------------------- wire helpers


def raw_act(session, robot_id: str, payload: bytes, seq: int | None = 1):
    att = json.dumps({"seq": seq}).encode() if seq is not None else None
    return list(session.get(f"dmil/@v1/robots/{robot_id}/act", payload=payload, attachment=att, timeout=2.0))


def act_ok(session, robot_id: str, obs: np.ndarray, seq: int = 1) -> tuple[np.ndarray, dict]:
    replies = raw_act(session, robot_id, obs.astype("<f4").tobytes(), seq)
    assert len(replies) == 1 and replies[0].ok is not None, replies
    return np.frombuffer(replies[0].ok.payload.to_bytes(), "<f4"), json.loads(replies[0].ok.attachment.to_bytes())


def act_err(session, robot_id: str, payload: bytes) -> dict:
    replies = raw_act(session, robot_id, payload)
    assert len(replies) == 1 and replies[0].err is not None, replies
    return json.loads(replies[0].err.payload.to_bytes())


def post(
    server, path: str, body: bytes | None, ctype: str | None, token: str | None = TOKEN, method: str = "POST"
) -> tuple[int, dict]:
    """One HTTP request; (status, the JSON body), for errors too (a body that is not JSON fails the test)."""
    status, payload = http(server, path, body, ctype, token, method)
    return status, json.loads(payload)


def http(
    server, path: str, body: bytes | None = None, ctype: str | None = None, token: str | None = TOKEN,
    method: str = "GET",
) -> tuple[int, bytes]:  # fmt: skip
    req = urllib.request.Request(server.url + path, data=body, method=method)
    if ctype:
        req.add_header("Content-Type", ctype)
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as err:
        return err.code, err.read()


def multipart(fields: dict[str, str], filename: str, data: bytes) -> tuple[bytes, str]:
    boundary = "dmilboundary7"
    parts = [
        f'--{boundary}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode() for k, v in fields.items()
    ]
    parts.append(
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="{filename}"\r\n'
        f"Content-Type: application/octet-stream\r\n\r\n".encode()
        + data
        + b"\r\n"
    )
    return b"".join(parts) + f"--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


def npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def raw_http(port: int, head: str, body_parts: list[bytes], timeout: float = 10.0) -> tuple[int, dict, float]:
    """Send a request by hand (head, then body parts), then read the answer: (status, its JSON, seconds)."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as sock:
        sock.sendall(head.replace("\n", "\r\n").encode() + b"\r\n")
        for part in body_parts:
            sock.sendall(part)
        start = time.monotonic()
        data = b""
        while b"\r\n\r\n" not in data or len(data.split(b"\r\n\r\n", 1)[1]) < content_length(data):
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    header, _, payload = data.partition(b"\r\n\r\n")
    return int(header.split()[1]), json.loads(payload), time.monotonic() - start


def content_length(data: bytes) -> int:
    match = re.search(rb"content-length: (\d+)", data.split(b"\r\n\r\n", 1)[0], re.IGNORECASE)
    return int(match[1]) if match else 1


def request_head(length: str | None, ctype: str = "application/json", chunked: bool = False) -> str:
    """The head of a POST /adapt written by hand (raw_http)."""
    lines = ["POST /adapt HTTP/1.1", "Host: 127.0.0.1", f"Authorization: Bearer {TOKEN}", f"Content-Type: {ctype}"]
    lines += [f"Content-Length: {length}"] if length else []
    lines += ["Transfer-Encoding: chunked"] if chunked else []
    return "\n".join(lines) + "\n"
