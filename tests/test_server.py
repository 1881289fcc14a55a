"""The policy server, end to end: a real `dmil-server` (uvicorn on 127.0.0.1) and real Zenoh sessions."""

from __future__ import annotations

import contextlib
import json
import signal
import threading
import time
import urllib.request

import numpy as np
import pytest
import zenoh
from server_harness import (
    ServerProcess,
    act_err,
    act_ok,
    multipart,
    npz_bytes,
    post,
    raw_act,
    raw_http,
    request_head,
    wait_until,
)

from dmil_deploy.client import PREFIX, ActClient, HTTPError, NoServer, ServerClient, error_reply_reason, open_session
from dmil_deploy.deploy.adaptation import adapt
from dmil_deploy.deploy.bundle import load_bundle
from dmil_deploy.envs import synthetic
from dmil_deploy.settings import AdaptSettings
from server.launch import free_port

pytestmark = pytest.mark.server

OBS = np.array([[-0.9, -0.8], [-0.5, -0.7], [-0.2, 0.1], [0.3, -0.4]], np.float32)


@pytest.fixture(scope="module")
def bundle_path(synthetic_bundle):
    return str(synthetic_bundle("point", steps=60, demos=10, hidden=32))


def demo_of(task_index: int, seed: int = 3):
    return synthetic.rollout_expert(synthetic.test_tasks()[task_index], np.random.default_rng(seed))


@pytest.fixture(scope="module")
def server(bundle_path, tmp_path_factory):
    state = tmp_path_factory.mktemp("state")
    srv = ServerProcess([bundle_path], state / "s", extra=["--max-body-mb", "1"]).wait_ready()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def session(server):
    s = open_session([server.zenoh_endpoint])
    yield s
    s.close()


# ---------------------------------------------------------------------------------------------------- basics


@pytest.mark.outcome
def test_register_adapt_act_matches_the_library(server, session, bundle_path) -> None:
    c = server.client
    assert c.register("arm-1")["version"] == 0
    base = load_bundle(bundle_path)
    demo = demo_of(0)
    out = c.adapt("arm-1", [demo], settings={"seed": 5})
    assert out["version"] == 1 and out["report"]["demos"] == 1 and out["report"]["steps"] == 30
    expected = adapt(base, [demo], AdaptSettings(seed=5))
    for seq, obs in enumerate(OBS, start=10):
        action, meta = act_ok(session, "arm-1", obs, seq)
        np.testing.assert_allclose(action, expected.act(obs)[0], atol=1e-5)
        assert meta["seq"] == seq and meta["version"] == 1 and meta["skill"] == expected.act(obs)[1]
        assert meta["stopped"] is False and meta["compute_us"] > 0
    assert c.robot("arm-1")["state"] == "serving" and len(c.robot("arm-1")["history"]) == 1


def test_health_models_and_metrics(server) -> None:
    get = lambda path: json.loads(urllib.request.urlopen(server.url + path, timeout=5).read())  # noqa: E731
    assert get("/v2/health/live") == {"live": True} and get("/v2/health/ready") == {"ready": True}
    meta = get("/v2/models/point")
    assert meta["name"] == "point" and meta["inputs"][0]["shape"] == [-1, 2]
    assert [m["name"] for m in get("/v2/models")["models"]] == ["point"]
    text = urllib.request.urlopen(server.url + "/metrics", timeout=5).read().decode()
    assert "dmil_act_compute_us_bucket" in text and "dmil_adaptations_total" in text


def test_spec_over_zenoh_and_act_client(server, session) -> None:
    server.client.register("arm-spec")
    client = ActClient(session, "arm-spec", timeout=0.5, unsigned=True)
    assert client.spec["obs_dim"] == 2 and client.spec["version"] == 0 and client.spec["protocol"] == 1
    r = client.act(OBS[0])
    assert r.fresh and r.version == 0 and r.action.shape == (2,)
    assert client.stats.sent == 1 and client.stats.fresh == 1


# ---------------------------------------------------------------------------------------------------- bad input


def unchanged(server, session, robot_id: str, before: tuple) -> None:
    action, meta = act_ok(session, robot_id, OBS[1])
    assert meta["version"] == before[1]["version"]
    np.testing.assert_array_equal(action, before[0])


@pytest.fixture
def robot(server, session):
    server.client.register("arm-bad")
    return "arm-bad", act_ok(session, "arm-bad", OBS[1])


def adapt_json(robot_id: str, obs, act) -> bytes:
    return json.dumps({"robot_id": robot_id, "demonstrations": [{"observations": obs, "actions": act}]}).encode()


def test_act_wrong_size(server, session, robot) -> None:
    err = act_err(session, robot[0], np.zeros(3, "<f4").tobytes())
    assert err["error"] == "bad_size" and "2 little-endian float32" in err["detail"]
    unchanged(server, session, *robot)


def test_act_nan_and_inf(server, session, robot) -> None:
    for bad in (np.nan, np.inf):
        err = act_err(session, robot[0], np.array([0.0, bad], "<f4").tobytes())
        assert err["error"] == "non_finite"
    unchanged(server, session, *robot)


@pytest.mark.parametrize(
    ("body", "status", "code", "text"),
    [
        (
            lambda r, d: adapt_json(r, np.zeros((10, 3)).tolist(), np.zeros((10, 2)).tolist()),
            422,
            "bad_size",
            "expects obs_dim=2",
        ),
        (
            lambda r, d: adapt_json(
                r, np.where(np.arange(len(d))[:, None] == 4, np.nan, d.observations).tolist(), d.actions.tolist()
            ).replace(b"NaN", b"NaN"),
            422,
            "non_finite",
            "first at step 4",
        ),
        (
            lambda r, d: json.dumps(
                {"robot_id": r, "demonstrations": [{"observations": [[1e999, 0.0]] * 5, "actions": [[0.0, 0.0]] * 5}]}
            ).encode(),
            422,
            "non_finite",
            "NaN or inf",
        ),
        (lambda r, d: adapt_json(r, [], []), 422, "empty", "has no steps"),
        (lambda r, d: json.dumps({"robot_id": r, "demonstrations": []}).encode(), 422, "empty", "non-empty list"),
        (
            lambda r, d: adapt_json(r, np.zeros((2001, 2)).tolist(), np.zeros((2001, 2)).tolist()),
            422,
            "too_long",
            "at most 2000",
        ),
        (lambda r, d: adapt_json(r, d.observations.tolist(), d.actions.tolist())[:-5], 422, "bad_json", "not valid"),
        (
            lambda r, d: json.dumps(
                {
                    "robot_id": r,
                    "model": "nope",
                    "demonstrations": [{"observations": d.observations.tolist(), "actions": d.actions.tolist()}],
                }
            ).encode(),
            404,
            "unknown_model",
            "no model 'nope'",
        ),
        (
            lambda r, d: json.dumps(
                {
                    "robot_id": r,
                    "settings": {"steps": 10**6},
                    "demonstrations": [{"observations": d.observations.tolist(), "actions": d.actions.tolist()}],
                }
            ).encode(),
            422,
            "bad_settings",
            "steps must be",
        ),
        (  # generation needs an embodiment that declares its frames: the tiny generic robot has none
            lambda r, d: json.dumps(
                {
                    "robot_id": r,
                    "settings": {"generate": 2},
                    "demonstrations": [{"observations": d.observations.tolist(), "actions": d.actions.tolist()}],
                }
            ).encode(),
            422,
            "generation_unavailable",
            "does not declare",
        ),
    ],
)
def test_adapt_json_refusals(server, session, robot, body, status, code, text) -> None:
    got_status, got = post(server, "/adapt", body(robot[0], demo_of(1)), "application/json")
    assert (got_status, got["error"]) == (status, code) and text in got["detail"], got
    unchanged(server, session, *robot)


def test_oversized_body(server, session, robot) -> None:
    big = adapt_json(robot[0], np.zeros((60000, 2)).tolist(), np.zeros((60000, 2)).tolist())
    assert len(big) > 1024 * 1024
    # answered before the body is read (the connection then closes), so read the answer before sending it
    status, got, _ = raw_http(server.http_port, request_head(str(len(big))), [])
    assert status == 413 and got["error"] == "too_large"
    unchanged(server, session, *robot)


def test_wrong_content_type(server, session, robot) -> None:
    status, got = post(server, "/adapt", b"robot_id=arm-bad", "text/plain")
    assert status == 415 and "application/json or multipart/form-data" in got["detail"]
    unchanged(server, session, *robot)


def test_npz_upload_works(server, session) -> None:
    d = demo_of(1)
    body, ctype = multipart(
        {"robot_id": "arm-npz"}, "demo.npz", npz_bytes(observations=d.observations, actions=d.actions)
    )
    status, got = post(server, "/adapt", body, ctype)
    assert status == 200 and got["version"] == 1 and got["report"]["demo_steps"] == len(d)
    assert act_ok(session, "arm-npz", OBS[0])[1]["version"] == 1


def test_malformed_npz(server, session, robot) -> None:
    d = demo_of(1)
    truncated = npz_bytes(observations=d.observations, actions=d.actions)[:200]
    body, ctype = multipart({"robot_id": robot[0]}, "demo.npz", truncated)
    status, got = post(server, "/adapt", body, ctype)
    assert status == 422 and got["error"] == "malformed_npz", got
    unchanged(server, session, *robot)


def test_npz_with_a_pickled_object_is_refused(server, session, robot) -> None:
    evil = np.empty(1, dtype=object)
    evil[0] = {"not": "numbers"}
    body, ctype = multipart({"robot_id": robot[0]}, "demo.npz", npz_bytes(observations=evil, actions=evil))
    status, got = post(server, "/adapt", body, ctype)
    assert status == 422 and got["error"] == "pickle_refused" and "allow_pickle" in got["detail"], got
    unchanged(server, session, *robot)


def test_unknown_robot(server) -> None:
    with pytest.raises(HTTPError) as info:
        server.client.robot("ghost")
    assert info.value.status == 404 and info.value.code == "unknown_robot"
    with pytest.raises(HTTPError, match="bad_robot_id"):
        server.client.register("bad id!")  # quoted by the client; refused by the server


def test_missing_or_wrong_token(server, session, robot) -> None:
    d = demo_of(1)
    for token in (None, "wrong"):
        status, got = post(
            server,
            "/adapt",
            adapt_json(robot[0], d.observations.tolist(), d.actions.tolist()),
            "application/json",
            token=token,
        )
        assert status == 401 and got["error"] == "unauthorized"
        with pytest.raises(HTTPError) as info:
            ServerClient(server.url, token=token).stop(robot[0])
        assert info.value.status == 401
    unchanged(server, session, *robot)


# ---------------------------------------------------------------------------------------------------- serving


def test_acts_keep_flowing_during_adaptation_and_robots_are_independent(server, session) -> None:
    c = server.client
    c.adapt("arm-a", [demo_of(0)])
    c.adapt("arm-b", [demo_of(3, seed=9)])
    a0, b0 = act_ok(session, "arm-a", OBS[2])[0], act_ok(session, "arm-b", OBS[2])[0]
    assert not np.allclose(a0, b0), "two robots adapted to different tasks answer alike"
    seen, errors, stop = [], [], threading.Event()
    own = open_session([server.zenoh_endpoint])

    def query() -> None:
        deadline = time.monotonic() + 60
        while not stop.is_set() and time.monotonic() < deadline:
            replies = raw_act(own, "arm-a", OBS[0].astype("<f4").tobytes())
            if len(replies) != 1 or replies[0].ok is None:
                errors.append(replies)
            else:
                seen.append(json.loads(replies[0].ok.attachment.to_bytes())["version"])
            time.sleep(0.002)

    t = threading.Thread(target=query)
    t.start()
    try:
        result: dict = {}
        worker = threading.Thread(
            target=lambda: result.update(c.adapt("arm-a", [demo_of(1)], settings={"steps": 1500}))
        )
        worker.start()
        assert wait_until(lambda: c.robot("arm-a")["state"] == "adapting", timeout=30)
        start = len(seen)
        with pytest.raises(HTTPError) as info:
            c.adapt("arm-a", [demo_of(2)])
        assert info.value.status == 409 and info.value.code == "adapting"
        assert wait_until(lambda: len(seen) >= start + 20, timeout=10)  # acts keep flowing...
        assert c.robot("arm-a")["state"] == "adapting"  # ... while the robot adapts
        during = len(seen) - start
        worker.join(120)
        assert result["version"] == 2
        wait_until(lambda: bool(seen) and seen[-1] == 2, timeout=5)  # the querying thread sees the new version
    finally:
        stop.set()
        t.join()
        own.close()
    assert not errors and during >= 20, (len(errors), during)
    assert seen == sorted(seen) and seen[0] == 1 and seen[-1] == 2
    np.testing.assert_array_equal(act_ok(session, "arm-b", OBS[2])[0], b0)  # arm-b untouched


def test_stop_and_resume(server, session) -> None:
    c = server.client
    c.adapt("arm-stop", [demo_of(0)])
    moving, _ = act_ok(session, "arm-stop", OBS[0])
    assert c.stop("arm-stop")["state"] == "stopped"
    held, meta = act_ok(session, "arm-stop", OBS[0])
    assert meta["stopped"] is True and np.array_equal(held, np.zeros(2, np.float32))
    assert c.resume("arm-stop")["state"] == "serving"
    again, meta = act_ok(session, "arm-stop", OBS[0])
    assert meta["stopped"] is False and np.array_equal(again, moving)


def test_rollback_and_delete(server, session) -> None:
    c = server.client
    c.adapt("arm-rb", [demo_of(0)])
    v1, _ = act_ok(session, "arm-rb", OBS[3])
    c.adapt("arm-rb", [demo_of(1)])
    assert c.rollback("arm-rb", 1)["version"] == 1
    back, meta = act_ok(session, "arm-rb", OBS[3])
    assert meta["version"] == 1 and np.array_equal(back, v1)
    with pytest.raises(HTTPError, match="unknown_version"):
        c.rollback("arm-rb", 7)
    c.delete("arm-rb")
    start = time.perf_counter()
    assert raw_act(session, "arm-rb", OBS[0].astype("<f4").tobytes()) == []
    assert time.perf_counter() - start < 0.5  # undeclared: the query ends at once


def test_query_for_a_robot_no_server_owns(server, session) -> None:
    start = time.perf_counter()
    with pytest.raises(NoServer, match="no server serves robot 'nobody'"):
        ActClient(session, "nobody", spec_timeout=0.3, unsigned=True)
    # a 1 s timeout: "at once" must mean far sooner than that
    spec = {"obs_dim": 2, "act_dim": 2, "control_rate_hz": 1.0, "channels": {"gripper": []}, "hold_action": [0.0, 0.0]}
    client = ActClient(session, "nobody", spec=spec, unsigned=True)
    start = time.perf_counter()
    r = client.act(OBS[0])
    assert not r.fresh and r.reason == "no_server" and time.perf_counter() - start < 0.25
    assert np.array_equal(r.action, np.zeros(2)) and client.stats.misses["no_server"] == 1


def test_a_reply_later_than_the_timeout_counts_as_a_timeout(server, session) -> None:
    """Zenoh answers a query that ran out of time with a plain-text error ('Timeout'), not the server's JSON."""
    slow = session.declare_queryable(f"{PREFIX}/robots/slowpoke/act", lambda query: time.sleep(0.3))
    try:
        spec = {"obs_dim": 2, "act_dim": 2, "control_rate_hz": 20.0, "channels": {"gripper": []},
                "hold_action": [0.0, 0.0]}  # fmt: skip
        client = ActClient(session, "slowpoke", spec=spec, unsigned=True)
        r = client.act(OBS[0])
        assert not r.fresh and r.reason == "timeout" and dict(client.stats.misses) == {"timeout": 1}
    finally:
        slow.undeclare()
    assert error_reply_reason(b'{"error": "bad_obs"}') == "error:bad_obs"
    assert error_reply_reason(b"something else") == "error:transport"


# ---------------------------------------------------------------------------------------------------- restarts


def test_restart_and_kill_during_adaptation_keep_the_last_committed_version(bundle_path, tmp_path) -> None:
    state = tmp_path / "state"
    srv = ServerProcess([bundle_path], state).wait_ready()
    try:
        srv.client.adapt("arm-r", [demo_of(0)])
        s = open_session([srv.zenoh_endpoint])
        v1, _ = act_ok(s, "arm-r", OBS[0])
        s.close()
    finally:
        # a clean shutdown (uvicorn shuts down gracefully, then re-raises SIGTERM)
        assert srv.stop() in (0, -signal.SIGTERM) and "Traceback" not in srv.output()
    srv = ServerProcess([bundle_path], state).wait_ready()
    try:
        assert srv.client.robot("arm-r")["version"] == 1
        threading.Thread(
            target=lambda: _swallow(lambda: srv.client.adapt("arm-r", [demo_of(1)], settings={"steps": 2000}))
        ).start()
        assert wait_until(lambda: srv.client.robot("arm-r")["state"] == "adapting", timeout=30)
    finally:
        srv.stop(signal.SIGKILL)
    srv = ServerProcess([bundle_path], state).wait_ready()
    try:
        robot = srv.client.robot("arm-r")
        assert robot["version"] == 1 and robot["state"] == "serving" and len(robot["history"]) == 1
        s = open_session([srv.zenoh_endpoint])
        again, meta = act_ok(s, "arm-r", OBS[0])
        s.close()
        assert meta["version"] == 1 and np.array_equal(again, v1)
    finally:
        srv.stop()


def _swallow(fn) -> None:
    with contextlib.suppress(Exception):
        fn()


def test_refuses_to_start_without_a_token(bundle_path, tmp_path) -> None:
    srv = ServerProcess([bundle_path], tmp_path / "s", token=None)
    assert srv.proc.wait(60) != 0
    assert "no API token" in srv.output()
    srv.stop()
    insecure = ServerProcess([bundle_path], tmp_path / "s2", token=None, extra=["--insecure"]).wait_ready()
    try:
        assert "INSECURE" in insecure.output()
        assert insecure.client.register("open-arm")["version"] == 0
    finally:
        insecure.stop()


def test_zenoh_config_file_is_honoured(bundle_path, tmp_path) -> None:
    port = free_port()
    cfg = tmp_path / "zenoh.json5"
    cfg.write_text(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                "scouting": {"multicast": {"enabled": False}},
            }
        )
    )
    srv = ServerProcess([bundle_path], tmp_path / "s", extra=["--zenoh-config", str(cfg)], zenoh_port=port)
    srv.wait_ready()
    try:
        srv.client.register("arm-cfg")
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        s = zenoh.open(c)
        assert ActClient(s, "arm-cfg", spec_timeout=5, unsigned=True).spec["robot_id"] == "arm-cfg"
        s.close()
    finally:
        srv.stop()


def test_environment_variables_set_every_option(monkeypatch) -> None:
    """The container starts dmil-server with no arguments: its options come from the environment."""
    from server.cli import parse_options

    monkeypatch.setenv("DMIL_INSECURE", "1")
    monkeypatch.setenv("DMIL_PORT", "9001")
    monkeypatch.setenv("DMIL_BODY_TIMEOUT_S", "2.5")
    monkeypatch.setenv("DMIL_BUNDLES", "a=/x,/y")
    monkeypatch.setenv("DMIL_ADAPT_THREADS", "2")
    args = parse_options([])
    assert args.insecure is True and args.port == 9001 and args.body_timeout_s == 2.5 and args.bundle == ["a=/x", "/y"]
    assert args.adapt_threads == 2
    monkeypatch.setenv("DMIL_INSECURE", "0")
    assert parse_options([]).insecure is False
    assert parse_options(["--port", "9002"]).port == 9002  # a flag wins over its variable
