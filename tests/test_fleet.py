"""Several dmil-servers on one Zenoh network through a dmil-router (docs/deployment.md), on 127.0.0.1: each robot
is served by the one server it is registered on, moves by DELETE then PUT, and when a server stops its robots
hold while the other server's robots keep being served. Real router, servers and Zenoh sessions."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh
from server_harness import ServerProcess, connected, fleet_server, post, repo_env, wait_until

from dmil_deploy.algo.config import make_config
from dmil_deploy.client import ActClient, ActResult, HTTPError, open_session
from dmil_deploy.deploy.bundle import initialised_bundle
from dmil_deploy.embodiments import PANDA_ROBOSUITE
from dmil_deploy.fleet import fleet, owners
from dmil_deploy.protocol import owner_key, server_key
from server.launch import REPO, RouterProcess, free_port

pytestmark = pytest.mark.server

OBS = np.linspace(-1, 1, PANDA_ROBOSUITE.obs_dim, dtype=np.float32)
GRIP = list(PANDA_ROBOSUITE.gripper_channels)


@dataclass
class Lab:
    bundle: str
    router: RouterProcess
    s1: ServerProcess
    s2: ServerProcess


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> str:
    """A Panda-sized bundle with initialised weights (these tests check the serving, not the policy's skill)."""
    root = tmp_path_factory.mktemp("panda")
    return str(initialised_bundle(root / "panda", make_config("cpu", hidden=32, depth=2), PANDA_ROBOSUITE,
                                  control_rate_hz=20.0))  # fmt: skip


@pytest.fixture(scope="module")
def lab(bundle, tmp_path_factory):
    root = tmp_path_factory.mktemp("fleet")
    router = RouterProcess(root)
    servers = [fleet_server([bundle], root / name, router, name) for name in ("s1", "s2")]
    try:
        yield Lab(bundle, router, *(s.wait_ready() for s in servers))
    finally:
        for s in servers:
            s.stop()
        router.stop()


def refusal(call) -> HTTPError:
    with pytest.raises(HTTPError) as info:
        call()
    return info.value


def test_a_robot_has_one_server_and_moves_by_delete_then_put(lab) -> None:
    lab.s1.client.register("arm-m")
    err = refusal(lambda: lab.s2.client.register("arm-m"))
    assert (err.status, err.code) == (409, "owned_elsewhere") and "'s1'" in err.detail, err
    demo = json.dumps({"robot_id": "arm-m", "demonstrations": [{"observations": [OBS.tolist()] * 5,
                                                                 "actions": [[0.0] * 7] * 5}]}).encode()  # fmt: skip
    status, body = post(lab.s2, "/adapt", demo, "application/json")  # the first /adapt registers: refused too
    assert (status, body["error"]) == (409, "owned_elsewhere"), body
    assert "arm-m" not in {r["robot_id"] for r in lab.s2.client.robots()}  # nothing changed on s2
    for old, new in [(lab.s1, lab.s2), (lab.s2, lab.s1)] * 3:  # each PUT right after the DELETE it follows
        old.client.delete("arm-m")
        moved = post(new, "/robots/arm-m", b"", None, method="PUT")
        assert moved[0] == 201, moved
    lab.s1.client.delete("arm-m")
    key = lab.s2.client.register("arm-m")["reply_key"]
    err = refusal(lambda: lab.s1.client.register("arm-m"))
    assert err.code == "owned_elsewhere" and "'s2'" in err.detail
    session = open_session([lab.router.endpoint])
    try:
        assert owners(session, "arm-m") == {"s2"}
        client = ActClient(session, "arm-m", timeout=5.0, reply_key=key)
        assert all(client.act(OBS).fresh for _ in range(5)) and not client.stats.misses
        client.close()
    finally:
        session.close()
    lab.s2.client.delete("arm-m")


def test_the_fleet_listing_names_the_servers_and_each_robots_owner(lab) -> None:
    lab.s1.client.register("arm-l1")
    lab.s2.client.register("arm-l2")
    cmd = [sys.executable, "-m", "dmil_deploy.router", "--fleet", "--connect", lab.router.endpoint]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=repo_env(), cwd=REPO, check=True)
    lines = out.stdout.splitlines()
    assert lines[0] == "servers up (2): s1, s2", out.stdout
    assert "arm-l1  s1" in lines and "arm-l2  s2" in lines, out.stdout
    lab.s1.client.delete("arm-l1")
    lab.s2.client.delete("arm-l2")


def test_a_second_server_of_an_id_that_is_up_does_not_start(lab, tmp_path) -> None:
    twin = fleet_server([lab.bundle], tmp_path / "twin", lab.router, "s2")
    try:
        assert twin.proc.wait(60) != 0 and "another server with id 's2' is up" in twin.output()
    finally:
        twin.stop()


def test_a_server_that_lost_its_router_registers_no_new_robot_until_it_is_back(bundle, tmp_path) -> None:
    """Without the router a server cannot see the other servers' claims: a robot new to it is refused (503
    no_router). When the router is back, the server reconnects by itself and serves its robots again."""
    router = RouterProcess(tmp_path)
    srv = fleet_server([bundle], tmp_path / "solo", router, "solo").wait_ready()
    robot = None
    try:
        key = srv.client.register("arm-r")["reply_key"]
        router.stop()
        assert wait_until(lambda: not registers(srv, "arm-probe", delete=True))  # the server saw its link close
        err = refusal(lambda: srv.client.register("arm-new"))
        assert (err.status, err.code) == (503, "no_router"), err
        assert srv.client.register("arm-r")["reply_key"] == key  # its own robot: answered as before
        router = RouterProcess(tmp_path, endpoint=router.endpoint)
        assert wait_until(lambda: registers(srv, "arm-new"))
        robot = open_session([router.endpoint])
        assert ActClient(robot, "arm-r", timeout=5.0, reply_key=key).act(OBS).fresh
        assert fleet(robot).robots == {"arm-new": ["solo"], "arm-r": ["solo"]}
    finally:
        if robot is not None:
            robot.close()
        srv.stop()
        router.stop()


def registers(server: ServerProcess, robot_id: str, delete: bool = False) -> bool:
    """Whether the server registers the robot now (False: it has no router); `delete`: and deletes it again."""
    try:
        server.client.register(robot_id)
        if delete:
            server.client.delete(robot_id)
        return True
    except HTTPError as err:
        assert err.code == "no_router", err
        return False


class Querying:
    """While inside: a robot's client queries `act` again and again from a thread (bounded in count and time)."""

    def __init__(self, client: ActClient, max_queries: int = 2000, max_s: float = 60.0) -> None:
        self.client, self.max_queries, self.max_s = client, max_queries, max_s
        self.results: list[ActResult] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run)

    def _run(self) -> None:
        deadline = time.monotonic() + self.max_s
        while not self.stop.is_set() and len(self.results) < self.max_queries and time.monotonic() < deadline:
            self.results.append(self.client.act(OBS))
            time.sleep(0.01)

    def __enter__(self) -> Querying:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()


def test_a_server_that_stops_leaves_its_robots_holding_and_the_others_served(lab) -> None:
    """Server 1 is killed (no graceful shutdown): its robot's client holds (zero motion, gripper kept) while server
    2's robot gets a fresh reply to every query; the listing drops server 1. The robot then moves to server 2, and
    server 1, restarted with the robot still in its state directory, leaves it to server 2."""
    key_a, key_b = lab.s1.client.register("arm-a")["reply_key"], lab.s2.client.register("arm-b")["reply_key"]
    robot_a, robot_b = open_session([lab.router.endpoint]), open_session([lab.router.endpoint])
    try:
        a = ActClient(robot_a, "arm-a", timeout=2.0, reply_key=key_a)
        b = ActClient(robot_b, "arm-b", timeout=5.0, reply_key=key_b)  # a generous bound: never a latency figure
        last = a.act(OBS)
        assert last.fresh and b.act(OBS).fresh
        with Querying(b) as during:
            wait_until(lambda: len(during.results) >= 5)
            lab.s1.stop(signal.SIGKILL)
            held = [a.act(OBS) for _ in range(3)]
            assert wait_until(lambda: "s1" not in fleet(robot_b).servers)
            seen = len(during.results)
            wait_until(lambda: len(during.results) >= seen + 20)  # server 2 keeps serving after the listing changed
        assert all(not r.fresh and r.reason in ("no_server", "timeout") for r in held), held
        for r in held:
            assert np.all(np.delete(r.action, GRIP) == 0) and np.array_equal(r.action[GRIP], last.action[GRIP])
        assert len(during.results) >= seen + 20 and all(r.fresh for r in during.results), [
            r.reason for r in during.results if not r.fresh
        ]
        listing = fleet(robot_b)
        assert listing.servers == ["s2"] and listing.robots == {"arm-b": ["s2"]}, listing

        moved_key = lab.s2.client.register("arm-a")["reply_key"]  # s1 is down: nobody owns arm-a
        lab.s1.start().wait_ready()
        restored = lab.s1.client.robot("arm-a")
        assert restored["state"] == "failed" and "'s2'" in restored["reason"], restored
        assert owners(robot_a, "arm-a") == {"s2"}
        moved = ActClient(robot_a, "arm-a", timeout=5.0, reply_key=moved_key)
        assert all(moved.act(OBS).fresh for _ in range(5)) and not moved.stats.misses  # s1 does not answer for it
        lab.s1.client.delete("arm-a")  # drops s1's copy only
        assert moved.act(OBS).fresh and fleet(robot_a).servers == ["s1", "s2"]
    finally:
        robot_a.close()
        robot_b.close()


def secured_fleet_configs(tmp_path: Path, endpoint: str) -> dict[str, Path]:
    """docs/zenoh/router-secured.json5's access-control list on plain tcp (no certificates here), with test users:
    the two servers and a robot of the list, and a rogue whose password is valid but who is in no subject."""
    docs = REPO / "docs" / "zenoh" / "router-secured.json5"
    acl = json.loads(zenoh.Config.from_file(str(docs)).get_json("access_control"))
    names = ("dmil-server-a", "dmil-server-b", "arm-1", "rogue")
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{name}:{name}-pw\n" for name in names))
    plain = {"scouting": {"multicast": {"enabled": False}}}
    configs = {
        name: {"mode": "client", "connect": {"endpoints": [endpoint]}, **plain,
               "transport": {"auth": {"usrpwd": {"user": name, "password": f"{name}-pw"}}}}
        for name in names
    }  # fmt: skip
    configs["router"] = {"mode": "router", "listen": {"endpoints": [endpoint]}, **plain, "access_control": acl,
                         "transport": {"auth": {"usrpwd": {"dictionary_file": str(users)}}}}  # fmt: skip
    for name, cfg in configs.items():
        (tmp_path / f"{name}.json5").write_text(json.dumps(cfg))
    return {name: tmp_path / f"{name}.json5" for name in configs}


def test_the_routers_access_control_list_keeps_a_rogue_owner_out(bundle, tmp_path) -> None:
    """With the router's ACL, a session with a valid password but in no subject cannot declare an owner token (it
    would block the robot's registration) or a server token; the servers still see each other's tokens."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = secured_fleet_configs(tmp_path, endpoint)
    router = RouterProcess(tmp_path, cfg["router"], endpoint)
    servers = [
        ServerProcess([bundle], tmp_path / name, extra=["--server-id", name, "--zenoh-config", str(cfg[user])])
        for name, user in (("lab-a", "dmil-server-a"), ("lab-b", "dmil-server-b"))
    ]
    sessions = []
    try:
        for s in servers:
            s.wait_ready()
        rogue = zenoh.open(zenoh.Config.from_file(str(cfg["rogue"])))
        sessions.append(rogue)
        tokens = [rogue.liveliness().declare_token(k) for k in (owner_key("arm-1", "rogue"), server_key("rogue"))]
        assert connected(rogue)  # what the rogue declared has reached the router
        key = servers[0].client.register("arm-1")["reply_key"]  # the rogue's owner token was not seen
        err = refusal(lambda: servers[1].client.register("arm-1"))  # the other server's is
        assert err.code == "owned_elsewhere" and "'lab-a'" in err.detail, err
        robot = open_session(config_file=str(cfg["arm-1"]))
        sessions.append(robot)
        client = ActClient(robot, "arm-1", timeout=5.0, reply_key=key)
        assert client.act(OBS).fresh
        listing = fleet(robot)
        assert listing.servers == ["lab-a", "lab-b"] and listing.robots == {"arm-1": ["lab-a"]}, listing
        for token in tokens:
            token.undeclare()
    finally:
        for session in sessions:
            session.close()
        for s in servers:
            s.stop()
        router.stop()


def test_a_server_id_must_be_a_key_chunk() -> None:
    from server.cli import main

    for bad in ("a/b", "**", "lab a", ""):
        with pytest.raises(SystemExit, match="must match"):
            main(["--server-id", bad, "--bundle", "unused", "--insecure"])
