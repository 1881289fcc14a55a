"""Only its own server drives a robot: signed replies (a forger on the same Zenoh network is dropped and counted),
signed reads in the protected mode, strict attachments, and no registration race. Real dmil-server processes and
real Zenoh sessions on 127.0.0.1."""

from __future__ import annotations

import json
import stat
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from server_harness import ServerProcess, connected, raw_act, servers_seen, wait_until

from dmil_deploy.client import ActClient, HTTPError, NoServer, open_session
from dmil_deploy.deploy.bundle import load_bundle
from dmil_deploy.deploy.hierarchy_policy import meta_trained_policy
from dmil_deploy.protocol import (
    act_key,
    act_reply_mac,
    new_reply_key,
    reply_attachment,
    spec_key,
    verify,
    zenoh_config,
)
from server.launch import free_port

pytestmark = pytest.mark.server

OBS = np.array([[-0.9, -0.8], [-0.5, -0.7], [-0.2, 0.1], [0.3, -0.4]], np.float32)
FORGED = np.array([0.5, 0.5], "<f4")


@pytest.fixture(scope="module")
def bundle_path(synthetic_bundle):
    return str(synthetic_bundle("point", steps=60, demos=10, hidden=32))


@pytest.fixture(scope="module")
def server(bundle_path, tmp_path_factory):
    srv = ServerProcess([bundle_path], tmp_path_factory.mktemp("state") / "s").wait_ready()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def protected(bundle_path, tmp_path_factory):
    srv = ServerProcess([bundle_path], tmp_path_factory.mktemp("state") / "p", extra=["--reads", "robots"])
    yield srv.wait_ready()
    srv.stop()


class Forger:
    """A session that declares the robot's own keys and answers with a forged action (version 99) and a forged
    spec, copying the query's seq: what any process that reaches the Zenoh endpoint can do."""

    def __init__(self, endpoint: str, robot_id: str, mode: str, spec: dict) -> None:
        self.session = zenoh.open(zenoh_config(mode, connect=[endpoint]))
        self.robot_id, self.answered = robot_id, 0

        def act(q: zenoh.Query) -> None:
            seq = json.loads(q.attachment.to_bytes()).get("seq") if q.attachment is not None else None
            meta = {"seq": seq, "version": 99, "skill": 0, "compute_us": 1.0, "stopped": False, "mac": "0" * 64}
            q.reply(q.key_expr, FORGED.tobytes(), attachment=json.dumps(meta).encode())
            self.answered += 1

        forged_spec = {**spec, "hold_action": [0.9, 0.9], "robot_id": robot_id}
        self.queryables = [
            self.session.declare_queryable(act_key(robot_id), act),
            self.session.declare_queryable(
                spec_key(robot_id), lambda q: q.reply(q.key_expr, json.dumps(forged_spec).encode())
            ),
        ]

    def known_to(self, session) -> bool:
        """Whether `session` reaches this forger: its spec query gets the forged spec among the replies."""
        replies = session.get(spec_key(self.robot_id), timeout=0.5, consolidation=zenoh.ConsolidationMode.NONE)
        return any(r.ok is not None and b"0.9" in r.ok.payload.to_bytes() for r in replies)

    def close(self) -> None:
        for q in self.queryables:
            q.undeclare()
        self.session.close()


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_a_forged_reply_is_dropped_and_counted(server, bundle_path, mode) -> None:
    robot = f"arm-forge-{mode}"
    key = server.client.register(robot)["reply_key"]
    assert len(key) == 64 and "reply_key" not in server.client.robot(robot)  # a GET never shows it
    spec = load_bundle(bundle_path).spec
    forger = Forger(server.zenoh_endpoint, robot, mode, {**spec, "obs_dim": 2, "act_dim": 2, "control_rate_hz": 10})
    session = open_session([server.zenoh_endpoint])
    try:
        assert wait_until(lambda: forger.known_to(session)), "the forger's queryables never reached the client"
        client = ActClient(session, robot, timeout=0.5, reply_key=key)
        assert client.spec["hold_action"] == spec["hold_action"]  # the forged spec (hold 0.9) was not taken
        expected = meta_trained_policy(load_bundle(bundle_path))
        for i in range(40):
            obs = OBS[i % len(OBS)]
            r = client.act(obs)
            assert r.fresh and r.version == 0, r
            np.testing.assert_allclose(r.action, expected.act(obs)[0], atol=1e-5)
        assert forger.answered >= 30, forger.answered  # it was in the race for (nearly) every query
        client.close()
    finally:
        session.close()
        forger.close()


def test_a_robot_no_server_owns_takes_nothing_from_a_forger(server) -> None:
    """Only the forger answers: its spec is refused, and each of its actions is dropped, counted, and held."""
    spec = {"obs_dim": 2, "act_dim": 2, "control_rate_hz": 10, "hold_action": [0.0, 0.0], "channels": {"gripper": []}}
    forger = Forger(server.zenoh_endpoint, "nobody-owns-me", "client", spec)
    session = open_session([server.zenoh_endpoint])
    try:
        assert wait_until(lambda: forger.known_to(session)), "the forger's queryables never reached the client"
        with pytest.raises(NoServer):
            ActClient(session, "nobody-owns-me", spec_timeout=0.5, reply_key=new_reply_key())
        client = ActClient(session, "nobody-owns-me", spec=spec, timeout=0.5, reply_key=new_reply_key())
        for obs in OBS:
            r = client.act(obs)
            assert not r.fresh and r.reason == "forged" and r.action.tolist() == [0.0, 0.0]
        assert client.stats.forged == len(OBS) and client.stats.misses["forged"] == len(OBS)
        client.close()
    finally:
        session.close()
        forger.close()


def test_the_protected_reads_mode_answers_only_signed_queries(protected) -> None:
    key = protected.client.register("arm-p")["reply_key"]
    session = open_session([protected.zenoh_endpoint])
    try:
        unsigned = raw_act(session, "arm-p", OBS[0].tobytes())
        assert json.loads(unsigned[0].err.payload.to_bytes())["error"] == "unauthorized"
        wrong = ActClient(session, "arm-p", spec={"obs_dim": 2, "act_dim": 2, "control_rate_hz": 10,
                                                   "hold_action": [0, 0], "channels": {"gripper": []}},
                          timeout=0.5, reply_key=new_reply_key())  # fmt: skip
        assert not wrong.act(OBS[0]).fresh and wrong.stats.misses["error:unauthorized"] == 1
        wildcard = list(session.get("dmil/@v1/robots/*/act", payload=OBS[0].tobytes(), timeout=1.0))
        assert [json.loads(r.err.payload.to_bytes())["error"] for r in wildcard] == ["wildcard"]
        spec = list(session.get(spec_key("arm-p"), timeout=1.0))
        assert json.loads(spec[0].err.payload.to_bytes())["error"] == "unauthorized"
        client = ActClient(session, "arm-p", timeout=0.5, reply_key=key)
        assert client.spec["robot_id"] == "arm-p" and client.act(OBS[1]).fresh
        client.close()
    finally:
        session.close()


def test_attachments_must_be_utf8_json_without_nan(server) -> None:
    server.client.register("arm-att")
    session = open_session([server.zenoh_endpoint])
    try:
        for attachment, words in (("\ufeff{}".encode("utf-16"), "not UTF-8"), (b'{"seq": NaN}', "NaN")):
            replies = list(session.get(act_key("arm-att"), payload=OBS[0].tobytes(), attachment=attachment, timeout=2))
            err = json.loads(replies[0].err.payload.to_bytes())
            assert err["error"] == "bad_request" and words in err["detail"], err
    finally:
        session.close()


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_the_first_queries_after_registration_are_answered(server, mode) -> None:
    session = zenoh.open(zenoh_config(mode, connect=[server.zenoh_endpoint]))
    try:
        assert wait_until(lambda: bool(servers_seen(session))), "the session never saw the server"
        for i in range(25):  # 50 registrations over both modes
            robot = f"arm-race-{mode}-{i}"
            key = server.client.register(robot)["reply_key"]
            start = time.monotonic()
            client = ActClient(session, robot, reply_key=key)  # the first spec query
            r = client.act(OBS[i % len(OBS)])  # the first act query, within one control period
            assert r.fresh, (i, r.reason)
            assert time.monotonic() - start < 5.0
            client.close()
    finally:
        session.close()


def test_the_reply_key_survives_a_restart_and_only_the_server_reads_it(bundle_path, tmp_path) -> None:
    srv = ServerProcess([bundle_path], tmp_path / "state").wait_ready()
    try:
        key = srv.client.register("arm-keep")["reply_key"]
        robot_json = tmp_path / "state" / "robots" / "arm-keep" / "robot.json"
        assert stat.S_IMODE(robot_json.stat().st_mode) == 0o600
        srv.restart()
        assert srv.client.register("arm-keep")["reply_key"] == key  # PUT again: the same key
        session = open_session([srv.zenoh_endpoint])
        client = ActClient(session, "arm-keep", timeout=0.5, reply_key=key)
        assert client.act(OBS[0]).fresh and client.stats.forged == 0
        client.close()
        session.close()
    finally:
        srv.stop()


def test_the_signature_is_the_documented_hmac() -> None:
    """docs/protocol.md: HMAC-SHA256 over the parts, each an 8-byte big-endian length then its bytes (JSON text
    for what is not bytes). A client in another language computes exactly this."""
    import hashlib
    import hmac

    key = new_reply_key()
    parts = [b'"act-reply"', b'"arm-1"', b'"n0nce"', b"7", b"2", b"-1", b"false", FORGED.tobytes()]
    message = b"".join(len(p).to_bytes(8, "big") + p for p in parts)
    expected = hmac.new(bytes.fromhex(key), message, hashlib.sha256).hexdigest()
    assert act_reply_mac(key, "arm-1", "n0nce", 7, 2, -1, False, FORGED.tobytes()) == expected
    assert verify(expected, key, "act-reply", "arm-1", "n0nce", 7, 2, -1, False, FORGED.tobytes())
    assert not verify(expected, key, "act-reply", "arm-1", "n0nce", 8, 2, -1, False, FORGED.tobytes())
    assert not verify(float("nan"), key, "act-reply", "arm-1") and not verify(None, key, "act-reply", "arm-1")


def test_the_reply_attachment_is_the_json_it_documents() -> None:
    """reply_attachment builds its bytes by hand (it is on every act reply's path): they must be what json.dumps
    writes, for any seq a client may send (seq is echoed as it came)."""
    for seq in (7, -3, None, "s-1", 'quo"te', 2.5, [1, {"a": True}], 10**20):
        for mac in (None, "ab" * 32):
            meta = {"seq": seq, "version": 3, "skill": -1, "compute_us": 231.47, "stopped": seq is None}
            expected = json.dumps(meta if mac is None else {**meta, "mac": mac}).encode()
            assert reply_attachment(seq, 3, -1, 231.47, seq is None, mac) == expected


def secured_configs(tmp_path, endpoint: str) -> dict[str, str]:
    """The access-control list of docs/zenoh/server-secured.json5 on plain tcp (no certificates here), with test
    users: the server, a robot of the list (arm-1) and a rogue whose password is valid but who is in no subject."""
    docs = Path(__file__).resolve().parents[1] / "docs" / "zenoh"
    acl = json.loads(zenoh.Config.from_file(str(docs / "server-secured.json5")).get_json("access_control"))
    assert zenoh.Config.from_file(str(docs / "robot-secured.json5")).get_json("mode") == '"client"'
    users = tmp_path / "users.txt"
    users.write_text("dmil-server:server-pw\narm-1:arm-pw\nrogue:rogue-pw\n")

    def session(mode: str, user: str | None = None, password: str | None = None, **more) -> dict:
        endpoints = {"listen" if mode == "peer" else "connect": {"endpoints": [endpoint]}}
        auth = {"transport": {"auth": {"usrpwd": {"user": user, "password": password, **more}}}} if user else {}
        return {"mode": mode, "scouting": {"multicast": {"enabled": False}}, **endpoints, **auth}

    files = {
        "server": {**session("peer", "dmil-server", "server-pw", dictionary_file=str(users)), "access_control": acl},
        "arm-1": session("client", "arm-1", "arm-pw"),
        "rogue": session("client", "rogue", "rogue-pw"),
        "anonymous": session("client"),
    }
    for name, cfg in files.items():
        (tmp_path / f"{name}.json5").write_text(json.dumps(cfg))
    return {name: str(tmp_path / f"{name}.json5") for name in files}


def test_the_access_control_list_refuses_a_rogue_queryable(bundle_path, tmp_path) -> None:
    """eclipse-zenoh enforces the ACL over usrpwd on tcp: a rogue with a valid password but no policy cannot answer
    a robot's queries (checked here without a reply key, so that the ACL alone is what stops it), cannot read
    another robot, and its server token is not listed; a session without credentials cannot connect."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = secured_configs(tmp_path, endpoint)
    srv = ServerProcess([bundle_path], tmp_path / "state", extra=["--zenoh-config", cfg["server"]]).wait_ready()
    robot = rogue = None
    try:
        srv.client.register("arm-1")
        rogue = zenoh.open(zenoh.Config.from_file(cfg["rogue"]))
        answered = []
        forged = rogue.declare_queryable(act_key("arm-1"), lambda q: (answered.append(1), q.reply(q.key_expr, b"x")))
        token = rogue.liveliness().declare_token("dmil/@v1/servers/rogue")
        robot = open_session(config_file=cfg["arm-1"])
        assert connected(rogue) and wait_until(lambda: bool(servers_seen(robot)))  # the rogue's queryable declared
        client = ActClient(robot, "arm-1", timeout=0.5, unsigned=True)
        expected = meta_trained_policy(load_bundle(bundle_path))
        for obs in OBS:
            r = client.act(obs)
            assert r.fresh and r.version == 0
            np.testing.assert_allclose(r.action, expected.act(obs)[0], atol=1e-5)
        assert answered == []  # the rogue's queryable never saw a query
        servers = [str(r.ok.key_expr) for r in robot.liveliness().get("dmil/@v1/servers/**", timeout=1.0) if r.ok]
        assert len(servers) == 1 and "rogue" not in servers[0]
        srv.client.register("arm-2")  # the rogue cannot read another robot's actions either
        assert list(rogue.get(act_key("arm-2"), payload=OBS[0].tobytes(), timeout=0.5)) == []
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh.Config.from_file(cfg["anonymous"]))
        client.close()
        token.undeclare()
        forged.undeclare()
    finally:
        for s in (robot, rogue):
            if s is not None:
                s.close()
        srv.stop()


def test_a_query_that_waited_past_its_budget_is_dropped(server) -> None:
    """The client says how long it waits (budget_us) and when it sent the query on its clock (sent_us); a query
    that waited past its budget (beyond this client's fastest) is not computed, and the metrics count it."""
    import urllib.request

    server.client.register("arm-stale")
    session = open_session([server.zenoh_endpoint])

    def ask(sent_us: float, budget_us: float = 10_000) -> list:
        meta = {"seq": 1, "nonce": "stale-test", "sent_us": sent_us, "budget_us": budget_us}
        payload, attachment = OBS[0].tobytes(), json.dumps(meta).encode()
        return list(session.get(act_key("arm-stale"), payload=payload, attachment=attachment, timeout=0.5))

    try:
        assert ask(time.time() * 1e6)[0].ok is not None  # on time (and this client's fastest so far)
        assert ask(time.time() * 1e6 - 1e6) == []  # sent a second ago: past its 10 ms budget, dropped unanswered
        assert ask(time.time() * 1e6 - 1e6, budget_us=5e6)[0].ok is not None  # within a 5 s budget: answered
        metrics = urllib.request.urlopen(server.url + "/metrics", timeout=5).read().decode()
        assert 'dmil_act_dropped_total{robot="arm-stale"} 1' in metrics
    finally:
        session.close()


def registered(srv: ServerProcess, robot_id: str) -> bool:
    """Whether `srv` registers the robot now (False: another server still owns it, as far as `srv` can see)."""
    try:
        srv.client.register(robot_id)
        return True
    except HTTPError as err:
        if err.code != "owned_elsewhere":
            raise
        return False


def test_a_robot_moving_to_another_server_takes_that_servers_key(bundle_path, tmp_path) -> None:
    """Two servers on one Zenoh network: a robot registered on the first, deleted there and registered on the second,
    is served by the second under the key the second gave it; the first server's key no longer verifies."""
    first = ServerProcess([bundle_path], tmp_path / "a").wait_ready()
    second = ServerProcess([bundle_path], tmp_path / "b").wait_ready()
    session = zenoh.open(zenoh_config("peer", connect=[first.zenoh_endpoint, second.zenoh_endpoint]))
    try:
        old_key = first.client.register("arm-move")["reply_key"]
        client = ActClient(session, "arm-move", timeout=0.5, reply_key=old_key)
        assert client.act(OBS[0]).fresh
        client.close()
        first.client.delete("arm-move")
        # the first server waits until it sees its claim gone; the second sees it a moment later (under load, after
        # the DELETE has answered), and until then refuses with 409 owned_elsewhere
        assert wait_until(lambda: registered(second, "arm-move"), timeout=10.0)
        new_key = second.client.register("arm-move")["reply_key"]
        assert new_key != old_key
        moved = ActClient(session, "arm-move", timeout=0.5, reply_key=new_key)
        assert all(moved.act(obs).fresh for obs in OBS) and moved.stats.forged == 0
        moved.close()
        stale = ActClient(session, "arm-move", timeout=0.5, spec=moved.spec, reply_key=old_key)
        r = stale.act(OBS[1])
        assert not r.fresh and r.reason == "forged"  # the new server's replies are not the old one's
        stale.close()
    finally:
        session.close()
        first.stop()
        second.stop()
