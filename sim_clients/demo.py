"""`make demo`: the main job. Starts dmil-server on loopback with the bundles the package ships, adapts each
simulated arm from ONE demonstration of a task it was not trained on, runs a few paced closed-loop episodes, and
prints what the arms measured. The server is stopped on exit, on Ctrl-C and on failure."""

from __future__ import annotations

import argparse
import os
import secrets
import subprocess
import sys
import tempfile
from pathlib import Path

from server.launch import ServerProcess
from sim_clients.cli import command

ROOT = Path(__file__).resolve().parent.parent
# One arm per simulator: the first shipped bundle of each, with a task it was not trained on.
ARMS = [
    ("bundles/metaworld-ml45", "metaworld", "door-unlock-v3"),  # an ML45 meta-test task
    ("bundles/metaworld-ml10", "metaworld", "drawer-open-v3"),  # an ML10 meta-test task
    ("bundles/panda", "robosuite", "Lift"),  # held out of the Panda family's training tasks
]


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
    token = secrets.token_hex(16)
    with tempfile.TemporaryDirectory(prefix="dmil-demo-") as state:
        print(f"starting dmil-server with {[b.name for b, _, _ in arms]}")
        server = ServerProcess([str(b) for b, _, _ in arms], Path(state) / "state", token=token)
        url, zenoh = server.url, server.zenoh_endpoint
        env = {**os.environ, "DMIL_TOKEN": token, "OMP_NUM_THREADS": "1"}
        try:
            server.wait_ready(timeout=90)
            print(f"dmil-server is up on {url} (Zenoh {zenoh})")
            results = []
            for bundle, sim, task in arms:
                print(f"\n== {sim}: {task} (1 demonstration, {args.episodes} paced episodes) ==", flush=True)
                options = {"task": task, "robot_id": f"{sim}-arm", "model": bundle.name, "episodes": args.episodes,
                           "seed": args.seed}  # fmt: skip
                rc = subprocess.run(command(sim, url, zenoh, ROOT / "demo-out", **options), env=env).returncode
                results.append((sim, task, rc))
            print("\nsummary (also in demo-out/*-report.json):")
            for sim, task, rc in results:
                print(f"  {sim} {task}: {'ok' if rc == 0 else f'FAILED (exit {rc})'}")
            return 0 if all(rc == 0 for *_, rc in results) else 1
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            return 130
        except (RuntimeError, TimeoutError) as err:  # the server did not come up: its log says why
            print(f"dmil-server failed: {err}", file=sys.stderr)
            return 1
        finally:
            server.stop()
            print("dmil-server stopped")


if __name__ == "__main__":
    sys.exit(main())
