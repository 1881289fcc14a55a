"""`make demo`: the main job. Starts dmil-server on loopback with the bundles the package ships, adapts each
simulated arm from ONE demonstration of a task it was not trained on, runs a few paced closed-loop episodes, and
prints what the arms measured. The server is stopped on exit, on Ctrl-C and on failure."""

from __future__ import annotations

import argparse
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dmil_deploy.client import ServerClient

ROOT = Path(__file__).resolve().parent.parent
# One arm per simulator: the first shipped bundle of each, with a task it was not trained on.
ARMS = [
    ("bundles/metaworld-ml45", "metaworld", "door-unlock-v3"),  # an ML45 meta-test task
    ("bundles/metaworld-ml10", "metaworld", "drawer-open-v3"),  # an ML10 meta-test task
    ("bundles/panda", "robosuite", "Lift"),  # held out of the Panda family's training tasks
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--episodes", type=int, default=3, help="paced closed-loop episodes per arm")
    p.add_argument(
        "--seed", type=int, default=0, help="which block of demonstration and episode seeds (as dmil-sim --seed)"
    )
    args = p.parse_args()
    arms, seen = [], set()
    for b, sim, task in ARMS:
        if sim not in seen and (ROOT / b / "spec.json").is_file():
            arms.append((ROOT / b, sim, task))
            seen.add(sim)
    if not arms:
        print("no shipped bundle found under bundles/ (see README: dmil export)", file=sys.stderr)
        return 1
    token, http_port, zenoh_port = secrets.token_hex(16), free_port(), free_port()
    url, zenoh = f"http://127.0.0.1:{http_port}", f"tcp/127.0.0.1:{zenoh_port}"
    env = {**os.environ, "DMIL_TOKEN": token, "OMP_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory(prefix="dmil-demo-") as state:
        cmd = [
            sys.executable,
            "-m",
            "server.cli",
            "--host",
            "127.0.0.1",
            "--port",
            str(http_port),
            "--zenoh-listen",
            zenoh,
            "--state-dir",
            state,
            "--log-level",
            "warning",
        ]
        for bundle, _, _ in arms:
            cmd += ["--bundle", str(bundle)]
        print(f"starting dmil-server on {url} (Zenoh {zenoh}) with {[b.name for b, _, _ in arms]}")
        server = subprocess.Popen(cmd, env=env)
        try:
            client = ServerClient(url, token)
            deadline = time.monotonic() + 90
            while not client.ready():
                if server.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("dmil-server did not come up")
                time.sleep(0.3)
            results = []
            for bundle, sim, task in arms:
                spec_name = bundle.name
                print(f"\n== {sim}: {task} (1 demonstration, {args.episodes} paced episodes) ==", flush=True)
                out = ROOT / "demo-out"
                rc = subprocess.run(
                    [
                        sys.executable,
                        "-m",
                        "sim_clients.cli",
                        sim,
                        "--task",
                        task,
                        "--robot-id",
                        f"{sim}-arm",
                        "--model",
                        spec_name,
                        "--episodes",
                        str(args.episodes),
                        "--seed",
                        str(args.seed),
                        "--server",
                        url,
                        "--zenoh",
                        zenoh,
                        "--out",
                        str(out),
                    ],
                    env=env,
                ).returncode
                results.append((sim, task, rc))
            print("\nsummary (also in demo-out/*-report.json):")
            for sim, task, rc in results:
                print(f"  {sim} {task}: {'ok' if rc == 0 else f'FAILED (exit {rc})'}")
            return 0 if all(rc == 0 for *_, rc in results) else 1
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return 130
        finally:
            server.send_signal(signal.SIGTERM)
            try:
                server.wait(20)
            except subprocess.TimeoutExpired:
                server.kill()
            print("dmil-server stopped")


if __name__ == "__main__":
    sys.exit(main())
