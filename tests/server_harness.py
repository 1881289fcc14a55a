"""Start real `dmil-server` processes on 127.0.0.1 for tests (real uvicorn, real Zenoh), and stop them."""

from __future__ import annotations

import io
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import IO

import numpy as np

from dmil_deploy.client import ServerClient
from sim_clients.demo import free_port  # one helper for the demo, the tests and the benchmarks

TOKEN = "test-token-123"
REPO = Path(__file__).resolve().parents[1]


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
    """The environment of a process started by a test: the suite's thread count, and this checkout's packages first
    (not an installed copy's)."""
    path = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    return {**os.environ, "OMP_NUM_THREADS": str(SUITE_THREADS), "PYTHONPATH": path}


class LoggedProcess:
    """A child process whose output goes to a log file: read it, stop the process."""

    proc: subprocess.Popen
    log: IO[str]

    def output(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return Path(self.log.name).read_text()[-3000:]

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout)
        self.log.close()
        return self.proc.returncode


class ServerProcess(LoggedProcess):
    def __init__(
        self,
        bundles: list[str],
        state_dir: Path,
        extra: list[str] | None = None,
        token: str | None = TOKEN,
        zenoh_port: int | None = None,
    ) -> None:
        self.http_port = free_port()
        self.zenoh_port = zenoh_port or free_port()
        self.url = f"http://127.0.0.1:{self.http_port}"
        self.zenoh_endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        args = [
            sys.executable,
            "-m",
            "server.cli",
            "--host",
            "127.0.0.1",
            "--port",
            str(self.http_port),
            "--state-dir",
            str(state_dir),
            "--log-level",
            "warning",
            "--adapt-threads",
            str(SUITE_THREADS),
        ]
        for b in bundles:
            args += ["--bundle", b]
        if not any(a.startswith(("--zenoh-config", "--zenoh-connect")) for a in extra or []):
            args += ["--zenoh-listen", self.zenoh_endpoint]
        args += extra or []
        env = repo_env()
        env.pop("DMIL_TOKEN", None)
        if token:
            env["DMIL_TOKEN"] = token
        self.args, self.env, self.state_dir = args, env, state_dir
        self.log = open(state_dir.parent / f"server-{self.http_port}.log", "w")  # noqa: SIM115
        self.proc = subprocess.Popen(args, stdout=self.log, stderr=subprocess.STDOUT, env=env, cwd=REPO)
        self.client = ServerClient(self.url, token=token)

    def restart(self) -> ServerProcess:
        """Stop (gracefully) and start again with the same arguments, ports and state directory."""
        assert self.stop() in (0, -signal.SIGTERM), self.output()
        return self.start().wait_ready()

    def start(self) -> ServerProcess:
        """Start the stopped server again with the same arguments, ports and state directory (not yet ready)."""
        self.log = open(self.log.name, "a")  # noqa: SIM115
        self.proc = subprocess.Popen(self.args, stdout=self.log, stderr=subprocess.STDOUT, env=self.env, cwd=REPO)
        return self

    def wait_ready(self, timeout: float = 60.0) -> ServerProcess:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"dmil-server exited with {self.proc.returncode}: {self.output()}")
            if self.client.ready():
                return self
            time.sleep(0.2)
        raise TimeoutError(f"dmil-server not ready in {timeout} s: {self.output()}")


class RouterProcess(LoggedProcess):
    """A real `dmil-router` (`python -m dmil_deploy.router`) listening on a free port of 127.0.0.1, or as a Zenoh
    config file says (then `endpoint` is the one the file listens on)."""

    def __init__(self, log_dir: Path, config: Path | None = None, endpoint: str | None = None) -> None:
        self.endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
        self.log = open(log_dir / "router.log", "w")  # noqa: SIM115
        where = ["--config", str(config)] if config else ["--listen", self.endpoint]
        args = [sys.executable, "-m", "dmil_deploy.router", *where]
        self.proc = subprocess.Popen(args, stdout=self.log, stderr=subprocess.STDOUT, env=repo_env(), cwd=REPO)
        deadline = time.monotonic() + 30.0
        while "listening on" not in self.output():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"dmil-router did not start: {self.output()}")
            time.sleep(0.05)


def fleet_server(bundles: list[str], state_dir: Path, router: RouterProcess, server_id: str) -> ServerProcess:
    """A dmil-server of a fleet: a Zenoh client of the router, named `server_id` (not yet ready)."""
    extra = ["--server-id", server_id, "--zenoh-mode", "client", "--zenoh-connect", router.endpoint]
    return ServerProcess(bundles, state_dir, extra=extra)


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
