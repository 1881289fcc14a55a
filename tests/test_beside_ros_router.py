"""dmil-server beside ROS 2's Zenoh router (docs/deployment.md, "Beside ROS 2's Zenoh router"), on 127.0.0.1.

rmw_zenoh's router (zenohd) holds the port dmil-server listens on by default, 7447. The server then connects to that
router as a Zenoh client instead of listening (`--zenoh-mode client --zenoh-connect ...`), and its robots reach it
through the router. A Python Zenoh session in router mode on a free port stands in for zenohd (the same router code:
zenohd is Zenoh's router as a program), and Zenoh sessions on ROS 2's keys stand in for ROS nodes (`0/<topic>/<type>/
<hash>` data, `@ros2_lv/0/...` graph tokens, as rmw_zenoh names them). Real server, router and sessions."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh
from server_harness import ServerProcess, connected, raw_act, wait_until

from dmil_deploy.algo.config import make_config
from dmil_deploy.client import ActClient, open_session
from dmil_deploy.deploy.bundle import initialised_bundle
from dmil_deploy.embodiments import PANDA_ROBOSUITE
from dmil_deploy.protocol import zenoh_config
from server.launch import REPO, free_port

pytestmark = pytest.mark.server

OBS = np.linspace(-1, 1, PANDA_ROBOSUITE.obs_dim, dtype=np.float32)
CHATTER = "0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b"
NODE_TOKEN = "@ros2_lv/0/1234/0/0/NN/%/%/talker"
ACT = "dmil/@v1/robots/arm-1/act"
PLAIN = {"scouting": {"multicast": {"enabled": False}}}


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> str:
    """A Panda-sized bundle with initialised weights (these tests check the routing, not the policy's skill)."""
    root = tmp_path_factory.mktemp("panda")
    return str(initialised_bundle(root / "panda", make_config("cpu", hidden=32, depth=2), PANDA_ROBOSUITE,
                                  control_rate_hz=20.0))  # fmt: skip


class Listener:
    """A subscriber that keeps the (key, payload) of every sample it gets."""

    def __init__(self, session, key: str) -> None:
        self.samples: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self) -> list[bytes]:
        with self.lock:
            return [p for _, p in self.samples]


def graph(session, timeout: float = 2.0) -> list[str]:
    """The ROS graph's tokens (domain 0) that `session` sees."""
    return [str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/0/**", timeout=timeout) if r.ok]


def robot_acts(server: ServerProcess, session, robot_id: str = "arm-1", n: int = 5) -> bool:
    """The robot registers and gets `n` fresh, signed actions through `session`."""
    key = server.client.register(robot_id)["reply_key"]
    client = ActClient(session, robot_id, timeout=5.0, reply_key=key)
    try:
        results = [client.act(OBS) for _ in range(n)]
    finally:
        client.close()
    return all(r.fresh for r in results) and all(np.all(np.isfinite(r.action)) for r in results)


def test_dmil_keys_never_match_ros_keys_or_a_catch_all() -> None:
    """`@v1` is a verbatim chunk: no wildcard matches it, so a ROS tool subscribing to `**` never sees act traffic,
    and dmil's keys and ROS 2's (`<domain>/...`, `@ros2_lv/...`) are disjoint."""
    dmil = zenoh.KeyExpr("dmil/@v1/**")
    for ros in ("**", "0/**", "*/**", "@ros2_lv/**", CHATTER, NODE_TOKEN):
        assert not dmil.intersects(zenoh.KeyExpr(ros)), ros


def test_the_server_connects_to_an_existing_router_and_its_robots_act_through_it(bundle, tmp_path) -> None:
    """A router holds the port (as zenohd holds 7447); the server connects to it as a client, a robot gets signed
    actions through it, and ROS-like traffic on the same router goes on as before."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=[endpoint]))
    sessions = [router]
    server = ServerProcess([bundle], tmp_path / "state", extra=["--zenoh-mode", "client", "--zenoh-connect", endpoint])
    try:
        talker, listener_session, robot = (open_session([endpoint]) for _ in range(3))
        sessions += [talker, listener_session, robot]
        listener = Listener(listener_session, "0/**")
        token = talker.liveliness().declare_token(NODE_TOKEN)
        server.wait_ready()
        assert robot_acts(server, robot)
        for i in range(3):
            talker.put(CHATTER, f"hello {i}".encode())
        assert wait_until(lambda: len(listener.payloads()) == 3), listener.payloads()
        assert all(key == CHATTER for key, _ in listener.samples)
        assert graph(robot) == [NODE_TOKEN]  # the ROS graph is there, on its own keys
        token.undeclare()
    finally:
        server.stop()
        for s in reversed(sessions):
            s.close()


def test_a_server_told_to_listen_on_the_routers_port_does_not_start(bundle, tmp_path) -> None:
    """What the default (`--zenoh-listen tcp/...:7447`, peer mode) does beside zenohd: the port is taken, and the
    server exits instead of serving nobody."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=[endpoint]))
    server = ServerProcess([bundle], tmp_path / "state", zenoh_port=int(endpoint.rsplit(":", 1)[1]))
    try:
        assert server.proc.wait(60) != 0, server.output()
    finally:
        server.stop()
        router.close()


def ros_router_configs(tmp_path: Path, endpoint: str) -> dict[str, Path]:
    """docs/zenoh/ros-router.json5's access-control list on plain tcp of 127.0.0.1, with test passwords: the ROS
    nodes' user, a dmil server's and a robot's."""
    doc = zenoh.Config.from_file(str(REPO / "docs" / "zenoh" / "ros-router.json5"))
    acl = json.loads(doc.get_json("access_control"))
    names = ("ros", "dmil-server-a", "arm-1")
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{name}:{name}-pw\n" for name in names))
    configs = {
        name: {"mode": "client", "connect": {"endpoints": [endpoint]}, **PLAIN,
               "transport": {"auth": {"usrpwd": {"user": name, "password": f"{name}-pw"}}}}
        for name in names
    }  # fmt: skip
    configs["router"] = {"mode": "router", "listen": {"endpoints": [endpoint]}, **PLAIN, "access_control": acl,
                         "transport": {"auth": {"usrpwd": {"dictionary_file": str(users)}}}}  # fmt: skip
    for name, cfg in configs.items():
        (tmp_path / f"{name}.json5").write_text(json.dumps(cfg))
    return {name: tmp_path / f"{name}.json5" for name in configs}


def test_the_ros_routers_access_control_list_keeps_ros_and_act_traffic_apart(bundle, tmp_path) -> None:
    """With docs/zenoh/ros-router.json5's list on the router: ROS nodes talk on ROS's keys; the robot gets its actions;
    a ROS node can neither query a robot's act key nor answer it, and a dmil session can neither publish on a ROS
    topic nor see one."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = ros_router_configs(tmp_path, endpoint)
    router = zenoh.open(zenoh.Config.from_file(str(cfg["router"])))
    sessions = [router]
    server = ServerProcess([bundle], tmp_path / "state", extra=["--zenoh-config", str(cfg["dmil-server-a"])])
    try:
        talker, node = (zenoh.open(zenoh.Config.from_file(str(cfg["ros"]))) for _ in range(2))
        robot, robot_2 = (open_session(config_file=str(cfg["arm-1"])) for _ in range(2))
        sessions += [talker, node, robot, robot_2]
        ros_seen, robot_seen = Listener(node, "0/**"), Listener(robot_2, "0/**")  # (a session gets its own puts)
        answered: list[str] = []
        node.declare_queryable(ACT, lambda q: answered.append(str(q.key_expr)))  # a ROS node posing as the server
        token = talker.liveliness().declare_token(NODE_TOKEN)
        server.wait_ready()
        assert connected(robot) and connected(node)

        assert robot_acts(server, robot)  # signed replies from the server, through the router
        replies = raw_act(robot, "arm-1", OBS.astype("<f4").tobytes())
        assert len(replies) == 1 and replies[0].ok is not None, replies
        assert answered == []  # only the server answered: the ROS node's queryable never ran
        assert raw_act(talker, "arm-1", OBS.astype("<f4").tobytes()) == []  # and a ROS node cannot query act
        assert graph(node) == [NODE_TOKEN]
        assert graph(robot, timeout=1.0) == []  # dmil does not see ROS's graph

        robot.put(CHATTER, b"from the robot")  # refused at the router
        assert connected(robot)  # a round trip through the router after the put: the router has dealt with it
        talker.put(CHATTER, b"from ROS")
        assert wait_until(lambda: b"from ROS" in ros_seen.payloads()), ros_seen.payloads()
        assert ros_seen.payloads() == [b"from ROS"]  # ROS got ROS's message and not the robot's
        assert connected(robot_2)  # a round trip after the router forwarded "from ROS" wherever it was allowed to
        assert robot_seen.payloads() == []  # and dmil sees no ROS topic
        token.undeclare()
    finally:
        server.stop()
        for s in reversed(sessions):
            s.close()
