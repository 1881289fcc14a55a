"""Makes docs/img/recorded-episode.png: one episode that a real dmil-server's flight recorder wrote (--record), of a
simulated Sawyer arm (`dmil-sim metaworld`, box-close-v3, held out of the shipped ML45 bundle's training) adapted
from one demonstration of the scripted expert, then driven over Zenoh for one episode; the episode downloaded as
its MCAP file and drawn by `dmil plot --episode`. The dmil-sim picture of the same episode (its step axis, its
outcome) is written beside it as recorded-episode-sim.png, and the LeRobot download imported with
`dmil import lerobot`, to show the commands of docs/deployment.md ("Recording") working.

    .venv/bin/python docs/img/make_recorded_episode.py [--out docs/img/recorded-episode.png]

Needs the sim extra (metaworld) and the server extra (mcap). About a minute on 2 cores, all on 127.0.0.1."""

from __future__ import annotations

import argparse
import io
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from server.launch import ServerProcess, child_env  # noqa: E402
from sim_clients.cli import command  # noqa: E402

TOKEN = "episode-token"
TASK, ROBOT = "box-close-v3", "arm-1"


def fetch(server: ServerProcess, path: str) -> bytes:
    req = urllib.request.Request(server.url + path, headers={"Authorization": f"Bearer {TOKEN}"})
    with urllib.request.urlopen(req, timeout=60) as r:
        return r.read()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=str(ROOT / "docs/img/recorded-episode.png"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        server = ServerProcess([str(ROOT / "bundles/metaworld-ml45")], tmp / "state", ["--record"], TOKEN)
        try:
            server.wait_ready()
            sim = command("metaworld", server.url, server.zenoh_endpoint, tmp / "sim", task=TASK, robot_id=ROBOT,
                          episodes=1)  # fmt: skip
            subprocess.run(sim, env=child_env(token=TOKEN), check=True)
            deadline = time.monotonic() + 30  # the episode closes --record-idle-s (5 s) after its last act
            while not (closed := [e for e in server.client.episodes(ROBOT) if e["frames"]]):
                assert time.monotonic() < deadline, "no recorded episode"
                time.sleep(0.5)
            episode = closed[-1]
            mcap = tmp / f"{episode['episode']}.mcap"
            mcap.write_bytes(fetch(server, f"/robots/{ROBOT}/episodes/{episode['episode']}?format=mcap"))
            data = fetch(server, f"/robots/{ROBOT}/episodes/{episode['episode']}?format=lerobot")
        finally:
            server.stop()
        dmil = [sys.executable, "-m", "dmil_deploy.cli"]
        subprocess.run([*dmil, "plot", "--episode", str(mcap), "--task", TASK, "--out", args.out], check=True)
        with tarfile.open(fileobj=io.BytesIO(data)) as tar:
            tar.extractall(tmp / "lerobot", filter="data")
        (dataset,) = (tmp / "lerobot").iterdir()
        subprocess.run([*dmil, "import", "lerobot", str(dataset), "--out", str(tmp / "imported"), "--embodiment",
                        "sawyer-metaworld"], check=True, env=child_env())  # fmt: skip
        (picture,) = (tmp / "sim").glob("*.png")
        shutil.copy(picture, Path(args.out).with_name(Path(args.out).stem + "-sim.png"))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
