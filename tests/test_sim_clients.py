"""Simulated arms close the loop through a real dmil-server, over HTTP and Zenoh only."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from server_harness import TOKEN, ServerProcess, wait_until

from dmil_deploy.algo.config import make_config
from dmil_deploy.client import ActClient, open_session
from dmil_deploy.deploy.bundle import initialised_bundle
from dmil_deploy.embodiments import FRANKA_KITCHEN, PANDA_ROBOSUITE, SAWYER_METAWORLD, EmbodimentMismatch
from sim_clients.cli import command

pytestmark = [pytest.mark.server, pytest.mark.sim]

pytest.importorskip("metaworld")


def small_bundle(root, name: str, emb, rate: float) -> str:
    """An arm-sized bundle with initialised weights: these tests check the loop, not the policy's skill."""
    return str(initialised_bundle(root / name, make_config("cpu", hidden=32, depth=2), emb, control_rate_hz=rate))


@pytest.fixture(scope="module")
def sawyer_bundle(tmp_path_factory):
    return small_bundle(tmp_path_factory.mktemp("sawyer"), "sawyer", SAWYER_METAWORLD, 80.0)


@pytest.fixture(scope="module")
def panda_bundle(tmp_path_factory):
    return small_bundle(tmp_path_factory.mktemp("panda"), "panda", PANDA_ROBOSUITE, 20.0)


@pytest.fixture(scope="module")
def kitchen_bundle(tmp_path_factory):
    return small_bundle(tmp_path_factory.mktemp("kitchen"), "kitchen", FRANKA_KITCHEN, 12.5)


ARMS = {  # model -> (its embodiment, another model the arm must refuse)
    "sawyer": (SAWYER_METAWORLD, "panda"),
    "panda": (PANDA_ROBOSUITE, "kitchen"),
    "kitchen": (FRANKA_KITCHEN, "sawyer"),
}


@pytest.mark.parametrize(
    ("sim", "package", "task", "model"),
    [
        ("metaworld", "metaworld", "reach-v3", "sawyer"),
        ("robosuite", "robosuite", "Lift", "panda"),
        ("kitchen", "gymnasium_robotics", "microwave,kettle,top-burner,light-switch", "kitchen"),
    ],
)
def test_dmil_sim_end_to_end(sawyer_bundle, panda_bundle, kitchen_bundle, tmp_path, sim, package, task, model) -> None:
    """Every arm against ONE server holding the three bundles; each client names its model."""
    pytest.importorskip(package)
    srv = ServerProcess([sawyer_bundle, panda_bundle, kitchen_bundle], tmp_path / "state").wait_ready()
    robot = f"{model}-1"
    try:
        out = tmp_path / "sim"
        options = {"task": task, "model": model, "robot_id": robot, "episodes": 2, "max_steps": 40}
        res = subprocess.run(
            command(sim, srv.url, srv.zenoh_endpoint, out, **options),
            capture_output=True,
            text=True,
            timeout=300,
            env={**__import__("os").environ, "DMIL_TOKEN": TOKEN},
        )
        assert res.returncode == 0, res.stderr[-2000:]
        report = json.loads((out / f"{task}-{robot}-report.json").read_text())
        assert report["episodes"] == 2 and report["version"] == 1 and report["model"] == model
        assert all(1 <= s <= 40 for s in report["steps"]) and 0 <= report["successes"] <= 2
        assert 0 < report["act_p50_us"] <= report["act_p99_us"] < 100_000
        # the arm refuses a model made for another embodiment, naming both (before it posts a demonstration)
        emb, other = ARMS[model]
        with pytest.raises(EmbodimentMismatch, match=f"for {ARMS[other][0].name}/.*produces {emb.key}"):
            srv.client.check_embodiment(emb.key, model=other)
        with pytest.raises(EmbodimentMismatch, match=f"is for {emb.name}/.*produces {ARMS[other][0].key}"):
            srv.client.check_embodiment(ARMS[other][0].key, robot_id=robot)  # against the model the robot is bound to
        srv.client.check_embodiment(emb.key, robot_id=robot)
        with pytest.raises(ValueError, match=r"serves \d models .*name the model or the robot"):
            srv.client.check_embodiment(emb.key)  # two models served, none named: refused, not skipped
        # Every action came from the server, but for a late reply or two on a loaded machine (one timeout in 80
        # queries was seen under load); a server that is broken or gone misses every query, and any other miss
        # (forged, malformed, an error reply, no server) is a failure.
        misses, queries = report["hold_actions"], sum(report["steps"])
        assert set(misses) <= {"timeout"}, misses
        assert misses.get("timeout", 0) <= max(2, queries // 20), (misses, queries)
        held = 0
        for png in report["skill_files"]:
            skills = json.loads(Path(png.replace(".png", ".json")).read_text())
            assert len(skills) in report["steps"] and all(-1 <= s < 3 for s in skills)
            held += skills.count(-1)  # a step that held (skill -1) is one of the late replies counted above
        assert held <= misses.get("timeout", 0), (held, misses)
        assert "successes" in res.stdout and "act latency p50" in res.stdout
        assert srv.client.robot(robot)["version"] == 1 and srv.client.robot(robot)["model"] == model
    finally:
        srv.stop()


def test_watchdog_holds_when_the_server_goes_and_resumes_when_it_returns(sawyer_bundle, tmp_path) -> None:
    state = tmp_path / "state"
    srv = ServerProcess([sawyer_bundle], state).wait_ready()
    port = srv.zenoh_port
    session = open_session([srv.zenoh_endpoint])
    try:
        srv.client.register("arm-w")
        client = ActClient(session, "arm-w", timeout=0.05, unsigned=True)
        obs = np.zeros(39, np.float32)
        first = client.act(obs)
        assert first.fresh
        srv.stop()  # the server goes away mid-episode
        held = []
        for _ in range(10):
            start = time.perf_counter()
            r = client.act(obs)
            assert time.perf_counter() - start < 0.5  # never hangs
            held.append(r)
        assert not any(r.fresh for r in held)
        assert sum(client.stats.misses.values()) == 10
        expected = np.array([0.0, 0.0, 0.0, first.action[3]], np.float32)  # zero motion, gripper kept
        assert all(np.array_equal(r.action, expected) for r in held)
        srv = ServerProcess([sawyer_bundle], state, zenoh_port=port).wait_ready()  # it comes back
        assert wait_until(lambda: client.act(obs).fresh, timeout=20, interval=0.1), "the client did not resume"
        assert client.act(obs).fresh
    finally:
        session.close()
        srv.stop()
