"""The flight recorder (server/recorder.py), end to end on real servers and real Zenoh clients: a recorded run of a
synthetic arm (episodes split by the client's mark and by a stop, a refused query among them) reads back with the
`mcap` reader and downloads as a LeRobot dataset that `dmil import lerobot` imports with the served actions bit for
bit and that /adapt takes, and so does one of the simulated Sawyer arm; a budget hit and a failing disk stop
recording with a counted error while serving goes on; kill -9 mid-episode leaves only whole episode files."""

from __future__ import annotations

import io
import json
import re
import signal
import subprocess
import sys
import tarfile
import threading

import numpy as np
import pytest
from server_harness import ServerProcess, act_err, http, post, repo_env, wait_until
from serving import JSON

from dmil_deploy.client import ActClient, open_session
from dmil_deploy.data.format import load_split
from dmil_deploy.data.recorded import read_episode
from dmil_deploy.eval.plots import plot_episode

pytestmark = pytest.mark.server
TOPICS = {"/observation", "/action", "/skill", "/latency", "/error"}


def record(srv, robot_id: str, on: bool = True) -> dict:
    status, body = post(srv, f"/robots/{robot_id}/record", json.dumps({"on": on}).encode(), JSON)
    assert status == 200, body
    return body


def listing(srv, robot_id: str) -> dict:
    status, body = http(srv, f"/robots/{robot_id}/episodes")
    assert status == 200, body
    return json.loads(body)


def counter(srv, name: str, label: str = "") -> float:
    text = http(srv, "/metrics")[1].decode()
    match = re.search(rf"^{name}{re.escape(label)} (\S+)$", text, re.MULTILINE)
    return float(match[1]) if match else 0.0


def drive(client: ActClient, states: np.ndarray, mark=None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Act on each state; (observation sent, action received) of each fresh reply."""
    client.episode = mark
    served = []
    for obs in states:
        r = client.act(obs)
        assert r.fresh, r.reason
        served.append((obs.astype(np.float32), r.action.copy()))
    return served


def registered(srv, robot_id: str) -> dict:
    status, body = post(srv, f"/robots/{robot_id}", b"", None, method="PUT")
    assert status in (200, 201), body
    return body


@pytest.fixture
def arm(tiny_bundle, tmp_path):
    """A server recording nothing until asked (its idle close at 30 s: the marks and the stop close here)."""
    srv = ServerProcess([tiny_bundle], tmp_path / "s", extra=["--record-idle-s", "30"]).wait_ready()
    session = open_session([srv.zenoh_endpoint])
    yield srv, session
    session.close()
    srv.stop()


def test_recorded_run_reads_back_and_imports_bit_for_bit(arm, tmp_path) -> None:
    srv, session = arm
    key = registered(srv, "arm")["reply_key"]
    assert listing(srv, "arm")["recording"] is False
    assert record(srv, "arm")["recording"] is True
    client = ActClient(session, "arm", timeout=1.0, reply_key=key)  # a loaded machine's late reply is no miss here
    rng = np.random.default_rng(3)
    first = drive(client, rng.uniform(-1, 1, (30, 3)), mark=0)
    second = drive(client, rng.uniform(-1, 1, (20, 3)), mark=1)  # the mark changes: episode 0 closes
    assert act_err(session, "arm", b"\x00" * 5)["error"] == "bad_size"  # refused: recorded in episode 1
    assert post(srv, "/robots/arm/stop", b"", None)[0] == 200  # closes episode 1
    assert wait_until(lambda: len(listing(srv, "arm")["episodes"]) == 2, 10)
    episodes = listing(srv, "arm")["episodes"]
    assert [(e["frames"], e["errors"], e["closed_by"], e["mark"]) for e in episodes] == [
        (30, 0, "client mark", "0"), (20, 1, "stopped", "1")]  # fmt: skip

    # the MCAP file, read with the mcap package's own reader: a JSON-schema channel per stream
    from mcap.reader import make_reader

    name = episodes[1]["episode"]
    status, data = http(srv, f"/robots/arm/episodes/{name}?format=mcap")
    assert status == 200
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert {c.topic for c in summary.channels.values()} == TOPICS
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    actions = [json.loads(m.data)["values"] for _, c, m in make_reader(io.BytesIO(data)).iter_messages(["/action"])]
    assert np.array_equal(np.array(actions, np.float32), np.array([a for _, a in second]))
    (tmp_path / "ep.mcap").write_bytes(data)
    assert read_episode(tmp_path / "ep.mcap").errors[0][1] == "bad_size"
    assert plot_episode(tmp_path / "ep.mcap", tmp_path / "ep.png").stat().st_size > 10_000

    # the LeRobot dataset: `dmil import lerobot` gives back what was sent and served, bit for bit
    status, data = http(srv, f"/robots/arm/episodes/{episodes[0]['episode']}?format=lerobot")
    assert status == 200
    (demo,) = import_lerobot_tar(data, tmp_path, "--action-kinds", "delta")
    assert np.array_equal(demo.observations, np.array([o for o, _ in first]))
    assert np.array_equal(demo.actions, np.array([a for _, a in first]))
    (upload,) = (tmp_path / "ds").glob("*/data/chunk-000/file-000.parquet")
    assert srv.client.adapt_file("arm-2", str(upload))["version"] == 1  # and /adapt takes the recording

    # under the token; nothing but a listed episode is read
    assert http(srv, "/robots/arm/episodes", token=None)[0] == 401
    assert http(srv, f"/robots/arm/episodes/{name}", token=None)[0] == 401
    assert http(srv, "/robots/arm/episodes/..%2Frobot.json")[0] == 404
    assert http(srv, f"/robots/arm/episodes/{name}?format=rosbag")[0] == 422
    assert post(srv, "/robots/arm/record", b'{"on": true}', JSON, token=None)[0] == 401
    client.close()


def import_lerobot_tar(data: bytes, out, *options: str) -> list:
    """Untar a LeRobot download and import it with `dmil import lerobot` (the command): its demonstrations."""
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(out / "ds", filter="data")
    (root,) = (out / "ds").iterdir()
    cmd = [sys.executable, "-m", "dmil_deploy.cli", "import", "lerobot", str(root), "--out", str(out / "imp"), *options]
    subprocess.run(cmd, check=True, env=repo_env(), capture_output=True, timeout=60)
    return [d for demos in load_split(out / "imp").values() for d in demos]


@pytest.mark.sim
def test_a_recorded_run_of_the_simulated_arm_imports_bit_for_bit(tmp_path) -> None:
    """The Sawyer arm (Meta-world, box-close-v3) adapted from one demonstration, one closed-loop episode through
    the real client: what the recorder wrote imports as the episode's observations and served actions, to the bit."""
    from serving import ML45

    from dmil_deploy.client import RemotePolicy
    from dmil_deploy.envs.registry import simulator
    from dmil_deploy.envs.rollout import eval_seed, fewshot_demos, run_episode

    srv = ServerProcess([ML45], tmp_path / "s", extra=["--record", "--record-idle-s", "1"]).wait_ready()
    adapter = simulator("metaworld").make_adapter("box-close-v3")
    session = open_session([srv.zenoh_endpoint])
    try:
        result = srv.client.adapt("arm", fewshot_demos(adapter, 1))
        client = ActClient(session, "arm", timeout=1.0, reply_key=result["reply_key"])
        client.episode = 0
        episode = run_episode(adapter, RemotePolicy(client), eval_seed(0), 120)
        assert not client.stats.misses, client.stats.misses  # every action the arm took was served
        client.close()
        assert wait_until(lambda: any(e["frames"] for e in srv.client.episodes("arm")), 15)
        (name,) = [e["episode"] for e in srv.client.episodes("arm") if e["frames"]]
        data = http(srv, f"/robots/arm/episodes/{name}?format=lerobot")[1]
        (demo,) = import_lerobot_tar(data, tmp_path, "--embodiment", "sawyer-metaworld")
        assert np.array_equal(demo.observations, np.asarray(episode.observations, np.float32))
        assert np.array_equal(demo.actions, np.asarray(episode.actions, np.float32))
    finally:
        session.close()
        adapter.close()
        srv.stop()


def test_budget_hit_stops_recording_and_serving_goes_on(tiny_bundle, tmp_path) -> None:
    srv = ServerProcess([tiny_bundle], tmp_path / "s", extra=["--record", "--record-max-gb", "1e-6"]).wait_ready()
    session = open_session([srv.zenoh_endpoint])
    try:
        client = ActClient(session, "arm", timeout=1.0, reply_key=registered(srv, "arm")["reply_key"])
        drive(client, np.zeros((40, 3)))
        assert post(srv, "/robots/arm/stop", b"", None)[0] == 200  # the episode closes: 1 KiB cannot hold it
        assert wait_until(lambda: counter(srv, "dmil_record_errors_total", '{reason="budget"}') == 1, 10)
        state = listing(srv, "arm")
        assert state["episodes"] == [] and state["fault"].startswith("budget") and state["recording"] is False
        assert post(srv, "/robots/arm/resume", b"", None)[0] == 200
        drive(client, np.zeros((20, 3)))  # serving went on
        assert record(srv, "arm")["fault"] is None  # turned on again: armed
        client.close()
    finally:
        session.close()
        srv.stop()


def test_failing_disk_stops_recording_and_serving_goes_on(tiny_bundle, tmp_path) -> None:
    """A record directory that cannot be made (a file stands there): a real OSError at the first episode."""
    (tmp_path / "not-a-dir").write_text("")
    extra = ["--record", "--record-dir", str(tmp_path / "not-a-dir")]
    srv = ServerProcess([tiny_bundle], tmp_path / "s", extra=extra).wait_ready()
    session = open_session([srv.zenoh_endpoint])
    try:
        client = ActClient(session, "arm", timeout=1.0, reply_key=registered(srv, "arm")["reply_key"])
        drive(client, np.zeros((10, 3)))
        assert wait_until(lambda: counter(srv, "dmil_record_errors_total", '{reason="disk"}') == 1, 10)
        assert listing(srv, "arm")["fault"].startswith("disk")
        drive(client, np.zeros((30, 3)))  # every act still served, none waited on the disk
        assert counter(srv, "dmil_record_errors_total", '{reason="disk"}') == 1  # counted once, not per act
        client.close()
    finally:
        session.close()
        srv.stop()


def test_kill_9_mid_episode_leaves_only_whole_episode_files(tiny_bundle, tmp_path) -> None:
    srv = ServerProcess([tiny_bundle], tmp_path / "s", extra=["--record"]).wait_ready()
    session = open_session([srv.zenoh_endpoint])
    client = ActClient(session, "arm", timeout=1.0, reply_key=registered(srv, "arm")["reply_key"])
    folder = tmp_path / "s" / "recordings" / "arm"
    done = threading.Event()

    def act_on() -> None:  # a new mark every 15 acts: episodes keep closing while one is always open
        n = 0
        while not done.is_set():
            client.episode = n // 15
            client.act(np.zeros(3))
            n += 1

    worker = threading.Thread(target=act_on)
    worker.start()
    try:
        assert wait_until(lambda: len(list(folder.glob("*.mcap"))) >= 3, 20)
        srv.stop(signal.SIGKILL)
    finally:
        done.set()
        worker.join()
        client.close()
        session.close()
    files = sorted(folder.glob("*.mcap"))
    assert list(folder.glob(".*.mcap.tmp"))  # the episode the kill interrupted, hidden
    for path in files:  # every visible file is a whole episode
        episode = read_episode(path)
        assert episode.meta["closed_by"] == "client mark" and 0 < len(episode) <= 15
    srv.start().wait_ready()  # the interrupted episode's hidden temporary is removed, the whole ones listed
    try:
        assert not list(folder.glob(".*"))
        assert [e["episode"] for e in listing(srv, "arm")["episodes"]] == [p.stem for p in files]
    finally:
        srv.stop()

