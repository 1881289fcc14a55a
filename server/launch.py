"""Start real `dmil-server` and `dmil-router` processes on 127.0.0.1, wait until they serve, and stop them: the one
launcher of `make demo` (sim_clients/demo.py), the tests (tests/server_harness.py) and the benchmarks. Needs only
the standard library and the robot-side client (no torch, no FastAPI): the processes it starts import the rest.

The children run this checkout's packages (its root first on PYTHONPATH, not an installed copy's) with
`threads` torch/OpenMP threads (`OMP_NUM_THREADS`, and the server's `--adapt-threads`)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import IO

from dmil_deploy.client import ServerClient

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def child_env(threads: int = 1, token: str | None = None) -> dict[str, str]:
    """The environment of a started process: `threads` threads, this checkout first, and the API token (or none)."""
    path = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONPATH": path}
    env.pop("DMIL_TOKEN", None)
    if token:
        env["DMIL_TOKEN"] = token
    return env


class LoggedProcess:
    """A child process whose output goes to a log file: read it, stop the process."""

    proc: subprocess.Popen
    log: IO[str]

    def output(self) -> str:
        """The last 3000 characters of its log."""
        if not self.log.closed:
            self.log.flush()
        return Path(self.log.name).read_text()[-3000:]

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        """Stop it (SIGTERM: gracefully; SIGKILL after `timeout`); returns its exit status."""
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
    """A real `dmil-server` on free ports of 127.0.0.1 (HTTP, and Zenoh unless `extra` sets a Zenoh config or
    endpoint) serving `bundles`, its state in `state_dir`, its log beside it. Started at once; `wait_ready()`."""

    def __init__(
        self,
        bundles: list[str],
        state_dir: Path,
        extra: list[str] | None = None,
        token: str | None = None,
        zenoh_port: int | None = None,
        threads: int = 1,
    ) -> None:
        self.http_port = free_port()
        self.zenoh_port = zenoh_port or free_port()
        self.url = f"http://127.0.0.1:{self.http_port}"
        self.zenoh_endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        args = [sys.executable, "-m", "server.cli", "--host", "127.0.0.1", "--port", str(self.http_port),
                "--state-dir", str(state_dir), "--log-level", "warning", "--adapt-threads", str(threads)]  # fmt: skip
        for b in bundles:
            args += ["--bundle", str(b)]
        if not any(a.startswith(("--zenoh-config", "--zenoh-connect")) for a in extra or []):
            args += ["--zenoh-listen", self.zenoh_endpoint]
        self.args, self.env, self.state_dir = [*args, *(extra or [])], child_env(threads, token), Path(state_dir)
        self.log = open(self.state_dir.parent / f"server-{self.http_port}.log", "w")  # noqa: SIM115
        self.proc = subprocess.Popen(self.args, stdout=self.log, stderr=subprocess.STDOUT, env=self.env)
        self.client = ServerClient(self.url, token=token)

    def restart(self) -> ServerProcess:
        """Stop (gracefully) and start again with the same arguments, ports and state directory."""
        code = self.stop()
        if code not in (0, -signal.SIGTERM):
            raise RuntimeError(f"dmil-server exited with {code} when stopped: {self.output()}")
        return self.start().wait_ready()

    def start(self) -> ServerProcess:
        """Start the stopped server again with the same arguments, ports and state directory (not yet ready)."""
        self.log = open(self.log.name, "a")  # noqa: SIM115
        self.proc = subprocess.Popen(self.args, stdout=self.log, stderr=subprocess.STDOUT, env=self.env)
        return self

    def wait_ready(self, timeout: float = 60.0) -> ServerProcess:
        """Wait until it answers /v2/health/ready; raise (with its log) if it exits or takes over `timeout` s."""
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
        self.log = open(Path(log_dir) / "router.log", "w")  # noqa: SIM115
        where = ["--config", str(config)] if config else ["--listen", self.endpoint]
        args = [sys.executable, "-m", "dmil_deploy.router", *where]
        self.proc = subprocess.Popen(args, stdout=self.log, stderr=subprocess.STDOUT, env=child_env())
        deadline = time.monotonic() + 30.0
        while "listening on" not in self.output():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"dmil-router did not start: {self.output()}")
            time.sleep(0.05)


def fleet_server(bundles: list[str], state_dir: Path, router: RouterProcess, server_id: str, **kw) -> ServerProcess:
    """A dmil-server of a fleet: a Zenoh client of the router, named `server_id` (not yet ready)."""
    extra = ["--server-id", server_id, "--zenoh-mode", "client", "--zenoh-connect", router.endpoint]
    return ServerProcess(bundles, state_dir, extra=extra, **kw)
