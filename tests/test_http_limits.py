"""A body over the limit gets a readable 413 {error, detail}, even from a client still writing it. The server answers
a declared length over the limit at once, says `Connection: close`, reads and drops the rest of the body (at most
twice the limit, for at most --body-timeout-s), then closes: a socket closed with unread bytes makes the kernel send a
reset, which a client still sending would see instead of the answer. Raw sockets and urllib against a real
dmil-server on 127.0.0.1; every loop bounded in bytes and time."""

from __future__ import annotations

import json
import re
import select
import socket
import time
from dataclasses import dataclass

import pytest
import server_harness
from server_harness import ServerProcess, http

from dmil_deploy.algo.config import make_config
from dmil_deploy.deploy.bundle import initialised_bundle
from dmil_deploy.embodiments import generic

pytestmark = pytest.mark.server

MiB = 2**20
LIMIT = 64 * MiB  # the server's default --max-body-mb
BODY_TIMEOUT_S = 4.0  # the server's --body-timeout-s here: also how long it drains an early-answered body
BODY_DEADLINE_S = 6.0  # the server's --body-deadline-s here: the most a whole body may take
TRICKLE_S = 1.0  # a trickling client's byte this often: well within the idle timeout, so only the deadline stops it
CHUNK = b"x" * (64 * 1024)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("http-limits")
    cfg = make_config("synthetic", hidden=16, depth=2, adapt={"steps": 5, "lr": 0.05})
    bundle = initialised_bundle(root / "tiny", cfg, generic(3, 2), obs_bound=1.0)
    limits = ["--body-timeout-s", str(BODY_TIMEOUT_S), "--body-deadline-s", str(BODY_DEADLINE_S)]
    srv = ServerProcess([str(bundle)], root / "s", extra=limits).wait_ready()
    yield srv
    srv.stop()


@dataclass
class Exchange:
    data: bytes  # everything the server sent
    sent: int  # body bytes written
    send_error: str | None  # what stopped the writing, if anything
    answered_first: bool  # the whole answer had been read when the writing stopped
    closed: str  # "eof" (the server closed cleanly), "reset", or "open" (still open when the client gave up)

    def answer(self) -> tuple[int, dict[str, str], dict]:
        head, _, body = self.data.partition(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        headers = dict(line.lower().split(": ", 1) for line in lines[1:])
        return int(lines[0].split()[1]), headers, json.loads(body[: int(headers["content-length"])])


def complete(data: bytes) -> bool:
    """Whether `data` holds a whole response (head, and a body as long as its Content-Length)."""
    head, sep, body = data.partition(b"\r\n\r\n")
    match = re.search(rb"content-length: (\d+)", head, re.IGNORECASE)
    return bool(sep and match and len(body) >= int(match[1]))


def read_ready(sock: socket.socket, into: bytearray) -> str | None:
    """Read what has already arrived, without waiting (at most 64 reads); how the connection ended, if it has."""
    for _ in range(64):
        if not select.select([sock], [], [], 0)[0]:
            return None
        try:
            chunk = sock.recv(65536)
        except ConnectionResetError:
            return "ConnectionResetError"
        if not chunk:
            return "eof"
        into += chunk
    return None


def read_until_closed(sock: socket.socket, into: bytearray, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        sock.settimeout(left)
        try:
            chunk = sock.recv(65536)
        except ConnectionResetError:
            return "reset"
        except TimeoutError:
            return "open"
        if not chunk:
            return "eof"
        into += chunk
    return "open"


def exchange(port: int, declared: int, body_bytes: int, read_while_sending: bool, wait_s: float = 30.0) -> Exchange:
    """POST /adapt declaring `declared` bytes, write `body_bytes` of them in chunks (reading what arrives between
    chunks, or not until the end), then read until the server closes."""
    head = server_harness.request_head(str(declared)).replace("\n", "\r\n").encode() + b"\r\n"
    data, sent, error, answered_first = bytearray(), 0, None, False
    deadline = time.monotonic() + wait_s
    with socket.create_connection(("127.0.0.1", port), timeout=wait_s) as sock:
        sock.sendall(head)
        while sent < body_bytes and time.monotonic() < deadline:
            error = read_ready(sock, data) if read_while_sending else None
            if error is None:
                try:
                    sock.sendall(CHUNK[: body_bytes - sent])
                    sent += min(len(CHUNK), body_bytes - sent)
                except (ConnectionError, TimeoutError) as err:  # a broken pipe, a reset; a server that stopped reading
                    error = type(err).__name__
            if error is not None:
                answered_first = complete(bytes(data))
                break
        closed = read_until_closed(sock, data, max(1.0, deadline - time.monotonic()))
    return Exchange(bytes(data), sent, error, answered_first, closed)


def assert_too_large(ex: Exchange) -> None:
    status, headers, body = ex.answer()
    assert (status, body["error"]) == (413, "too_large") and body["detail"], (status, body)
    assert headers["connection"] == "close" and headers["content-type"] == "application/json"


@pytest.mark.parametrize("read_while_sending", [True, False], ids=["reads-while-sending", "sends-then-reads"])
def test_a_truthful_body_over_the_limit_gets_a_readable_413_and_a_clean_close(server, read_while_sending) -> None:
    size = 65 * MiB  # declared truthfully, and all of it sent
    ex = exchange(server.http_port, size, size, read_while_sending)
    assert ex.send_error is None and ex.sent == size, ex.send_error  # the server took the whole body...
    assert ex.closed == "eof"  # ...and then closed, with nothing unread: no reset
    assert_too_large(ex)


def test_a_client_that_writes_its_body_before_it_reads_sees_the_413(server) -> None:
    """urllib writes the whole body, then reads; and asks for Connection: close (a reset used to beat the answer)."""
    status, payload = http(server, "/adapt", b"x" * (65 * MiB), "application/json", method="POST")
    assert status == 413 and json.loads(payload)["error"] == "too_large"


def test_a_body_past_the_drain_bound_is_cut_off_after_its_answer(server) -> None:
    """A client that keeps writing past twice the limit (its Content-Length says 100 GB) has the 413 in hand long
    before the server stops reading and closes."""
    ex = exchange(server.http_port, 100 * 10**9, 4 * LIMIT, read_while_sending=True)
    assert ex.send_error is not None and 2 * LIMIT <= ex.sent < 4 * LIMIT, (ex.send_error, ex.sent)
    assert ex.answered_first and ex.closed in ("eof", "reset")
    assert_too_large(ex)


def test_a_client_that_stops_sending_is_answered_at_once_and_closed_after_the_body_timeout(server) -> None:
    start = time.monotonic()
    with socket.create_connection(("127.0.0.1", server.http_port), timeout=10) as sock:
        sock.sendall(server_harness.request_head(str(100 * 10**9)).replace("\n", "\r\n").encode() + b"\r\n" + CHUNK)
        data = bytearray()
        while not complete(bytes(data)) and time.monotonic() - start < 5 and not read_ready(sock, data):
            time.sleep(0.01)
        answered = time.monotonic() - start
        closed = read_until_closed(sock, data, BODY_TIMEOUT_S + 5)
    waited = time.monotonic() - start
    assert_too_large(Exchange(bytes(data), len(CHUNK), None, True, closed))
    assert answered < 2 and closed == "eof" and BODY_TIMEOUT_S - 0.5 < waited < BODY_TIMEOUT_S + 4, (answered, waited)


def test_a_body_trickled_a_byte_at_a_time_is_refused_at_the_body_deadline(server) -> None:
    """Every byte comes within the idle timeout, so only the whole body's deadline ends the request: 408
    body_too_slow at --body-deadline-s, not when the client (here: 1000 bytes at a byte a second) is done."""
    start, data, ended = time.monotonic(), bytearray(), None
    with socket.create_connection(("127.0.0.1", server.http_port), timeout=10) as sock:
        sock.sendall(server_harness.request_head("1000").replace("\n", "\r\n").encode() + b"\r\n")
        while not complete(bytes(data)) and not ended and time.monotonic() - start < BODY_DEADLINE_S + 6:
            sock.sendall(b"x")
            select.select([sock], [], [], TRICKLE_S)
            ended = read_ready(sock, data)
    answered = time.monotonic() - start
    assert complete(bytes(data)), f"no answer after {answered:.1f} s of a byte every {TRICKLE_S:g} s ({ended})"
    status, headers, got = Exchange(bytes(data), 0, None, True, "open").answer()
    assert (status, got["error"]) == (408, "body_too_slow") and "--body-deadline-s" in got["detail"], got
    assert headers["connection"] == "close" and BODY_DEADLINE_S - 0.5 < answered < BODY_DEADLINE_S + 3, answered


def test_requests_whose_bodies_are_read_keep_their_connection(server) -> None:
    """Only an early answer closes: a registration (its body read) and a GET leave the connection open for more."""
    body = b'{"model": "tiny"}'
    requests = [
        f"PUT /robots/arm-keep HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {server_harness.TOKEN}\r\n"
        f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n".encode()
        + body,
        b"GET /robots/arm-keep HTTP/1.1\r\nHost: x\r\n\r\n",
    ]
    with socket.create_connection(("127.0.0.1", server.http_port), timeout=10) as sock:
        for request in requests:
            sock.sendall(request)
            data, deadline = bytearray(), time.monotonic() + 10
            while not complete(bytes(data)) and time.monotonic() < deadline:
                chunk = sock.recv(65536)
                assert chunk, "the server closed a connection it should have kept"
                data += chunk
            status, headers, got = Exchange(bytes(data), 0, None, True, "open").answer()
            assert status in (200, 201) and got["robot_id"] == "arm-keep" and "connection" not in headers
