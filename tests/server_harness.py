"""Start real `dmil-server` processes on 127.0.0.1 for tests (real uvicorn, real Zenoh), and stop them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from dmil_deploy.client import ServerClient
from sim_clients.demo import free_port  # one helper for the demo, the tests and the benchmarks

TOKEN = "test-token-123"


class ServerProcess:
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
        ]
        for b in bundles:
            args += ["--bundle", b]
        if not any(a.startswith("--zenoh-config") for a in extra or []):
            args += ["--zenoh-listen", self.zenoh_endpoint]
        args += extra or []
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        env.pop("DMIL_TOKEN", None)
        if token:
            env["DMIL_TOKEN"] = token
        self.log = open(state_dir.parent / f"server-{self.http_port}.log", "w")  # noqa: SIM115
        self.proc = subprocess.Popen(args, stdout=self.log, stderr=subprocess.STDOUT, env=env)
        self.client = ServerClient(self.url, token=token)

    def wait_ready(self, timeout: float = 60.0) -> ServerProcess:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"dmil-server exited with {self.proc.returncode}: {self.output()}")
            if self.client.ready():
                return self
            time.sleep(0.2)
        raise TimeoutError(f"dmil-server not ready in {timeout} s: {self.output()}")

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
