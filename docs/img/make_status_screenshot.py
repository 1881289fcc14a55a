"""Makes docs/img/status-page.png: the operator page (docs/status-page.md) of a real dmil-server with two robots,
arm-1 on the shipped Meta-world bundle and arm-2 on the Panda bundle, each adapted from one demonstration that the
scripted expert records in the simulator (box-close-v3 and Lift, both held out of their bundles' training). Each
robot then replays its demonstration's observations as act queries at 50 Hz through `ActClient`, so the skill strip
shows the sub-skills the adapted hierarchy picks along the task; arm-2 is then stopped (a grey hold band) and sent
one malformed query (an error row). The picture is taken just after arm-1's hierarchy switched skills.

    .venv/bin/python docs/img/make_status_screenshot.py [--out docs/img/status-page.png]

Needs the sim extra (metaworld, robosuite), Debian's chromium and chromium-driver, and selenium (the dev extra).
About a minute on 2 cores. Everything runs on 127.0.0.1."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from dmil_deploy.client import ActClient, open_session  # noqa: E402
from server.launch import ServerProcess  # noqa: E402

TOKEN = "screenshot-token"
PERIOD_S = 0.02  # 50 Hz


def demo_of(sim: str, task: str):
    from dmil_deploy.envs.registry import simulator
    from dmil_deploy.envs.rollout import fewshot_demos

    adapter = simulator(sim).make_adapter(task)
    try:
        return fewshot_demos(adapter, 1)[0]
    finally:
        adapter.close()


class Replay(threading.Thread):
    """Sends the demonstration's observations, in order and over again, as act queries at 50 Hz."""

    def __init__(self, client: ActClient, observations: np.ndarray) -> None:
        super().__init__(daemon=True)
        self.client, self.observations, self.stop = client, observations, threading.Event()

    def run(self) -> None:
        i, next_t = 0, time.perf_counter()
        while not self.stop.is_set():
            self.client.act(self.observations[i % len(self.observations)])
            i += 1
            next_t += PERIOD_S
            time.sleep(max(0.0, next_t - time.perf_counter()))


def browser(width: int, height: int):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--hide-scrollbars"):
        options.add_argument(arg)
    options.add_argument(f"--window-size={width},{height}")
    return webdriver.Chrome(service=Service(shutil.which("chromedriver") or "/usr/bin/chromedriver"), options=options)


def recent_switch(srv: ServerProcess, robot_id: str, within: int = 10) -> bool:
    """Whether the robot's last `within` acts hold a skill switch (the page shows them half a second later)."""
    with urllib.request.urlopen(srv.url + "/ui/live", timeout=5) as answer:  # --reads open: no token needed
        robots = json.loads(answer.read())["robots"]
    live = next(r["live"] for r in robots if r["robot_id"] == robot_id)
    return len(set(live["skills"][-within:])) > 1 and len(live["skills"]) >= 300


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=str(ROOT / "docs" / "img" / "status-page.png"))
    args = parser.parse_args()
    box, lift = demo_of("metaworld", "box-close-v3"), demo_of("robosuite", "Lift")
    with tempfile.TemporaryDirectory() as tmp:
        bundles = [str(ROOT / "bundles" / "metaworld-ml45"), str(ROOT / "bundles" / "panda")]
        srv = ServerProcess(bundles, Path(tmp) / "state", token=TOKEN, extra=["--server-id", "lab-a"]).wait_ready()
        session = open_session([srv.zenoh_endpoint])
        replays, driver = [], None
        try:
            c = srv.client
            c.adapt("arm-1", [box], model="metaworld-ml45", settings={"steps": 10})
            out = c.adapt("arm-1", [box], model="metaworld-ml45")
            key1 = out["reply_key"]
            key2 = c.adapt("arm-2", [lift], model="panda", settings={"clip_actions": True})["reply_key"]
            arm1 = ActClient(session, "arm-1", reply_key=key1, timeout=0.2)
            arm2 = ActClient(session, "arm-2", reply_key=key2, timeout=0.2)
            replays = [Replay(arm1, box.observations), Replay(arm2, lift.observations)]
            for r in replays:
                r.start()
            driver = browser(1500, 1500)
            driver.get(srv.url + "/")
            driver.find_element("css selector", "#token").send_keys(TOKEN)
            driver.find_element("css selector", "#token-use").click()
            time.sleep(9.0)  # both strips fill (400 acts at 50 Hz)
            list(session.get("dmil/@v1/robots/arm-2/act", payload=b"\0" * 8, timeout=1.0))  # a malformed query
            c.stop("arm-2")  # from now on a grey hold band at the end of its strip
            time.sleep(2.5)
            deadline = time.monotonic() + 10  # the demonstration loops every 2.2 s, and switches skills in each
            while not recent_switch(srv, "arm-1") and time.monotonic() < deadline:
                time.sleep(0.02)
            time.sleep(0.6)  # the page's next poll
            height = driver.execute_script("return document.querySelector('footer').getBoundingClientRect().bottom")
            viewport = {"width": 1500, "height": min(int(height) + 4, 2400), "deviceScaleFactor": 1, "mobile": False}
            driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", viewport)  # the whole page, no more
            time.sleep(0.3)
            driver.save_screenshot(args.out)
            print(f"wrote {args.out}")
        finally:
            for r in replays:
                r.stop.set()
                r.join(2)
            if driver is not None:
                driver.quit()
            session.close()
            srv.stop()


if __name__ == "__main__":
    main()
