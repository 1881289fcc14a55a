"""The model repository (docs/protocol.md, "Model repository"): bundles loaded and unloaded on a running server
while robots act, bad bundles refused with nothing changed, concurrent loads, the token, and restarts."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import signal
import tarfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from server_harness import TOKEN, ServerProcess, post, wait_until
from serving import ACROSS_RESTART, JSON, tiny_demo

from dmil_deploy.algo.config import make_config
from dmil_deploy.client import ActClient, open_session
from dmil_deploy.deploy.bundle import bundle_digest, initialised_bundle
from dmil_deploy.embodiments import generic

pytestmark = pytest.mark.server
OBS = np.array([0.1, -0.2, 0.3], np.float32)


def tiny(path: Path, seed: int) -> Path:
    cfg = make_config("synthetic", hidden=16, depth=2, adapt={"steps": 20, "lr": 0.05})
    return initialised_bundle(path, cfg, generic(3, 2), obs_bound=1.0, seed=seed)


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("repo") / "bundles"
    v1, v2 = tiny(root / "tiny-v1", 0), tiny(root / "tiny-v2", 1)
    shutil.copytree(v2, root / "truncated")
    weights = root / "truncated" / "weights.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    shutil.copytree(v2, root / "mismatch")
    spec = json.loads((root / "mismatch" / "spec.json").read_text())
    spec["architecture"]["high_hidden"] = [32, 32]
    (root / "mismatch" / "spec.json").write_text(json.dumps(spec))
    shutil.copytree(v2, root / "other-onnx")
    shutil.copy(v1 / "hierarchy.onnx", root / "other-onnx" / "hierarchy.onnx")
    return root


@pytest.fixture(scope="module")
def server(bundle_dir, tmp_path_factory):
    state = tmp_path_factory.mktemp("repo-state") / "s"
    extra = ["--bundle-dir", str(bundle_dir)]
    srv = ServerProcess([f"tiny={bundle_dir / 'tiny-v1'}"], state, extra=extra).wait_ready()
    yield srv
    srv.stop()


def load(srv, name: str, path: str | None = None, token: str | None = TOKEN) -> tuple[int, dict]:
    body = json.dumps({"parameters": {"path": path}} if path else {}).encode()
    return post(srv, f"/v2/repository/models/{name}/load", body, JSON, token)


def load_tar(srv, name: str, data: bytes) -> tuple[int, dict]:
    return post(srv, f"/v2/repository/models/{name}/load", data, "application/x-tar")


def unload(srv, name: str, force: bool = False, token: str | None = TOKEN) -> tuple[int, dict]:
    body = json.dumps({"parameters": {"force": force}}).encode()
    return post(srv, f"/v2/repository/models/{name}/unload", body, JSON, token)


def index(srv) -> list[dict]:
    status, entries = post(srv, "/v2/repository/index", b"{}", JSON)
    assert status == 200
    return entries


def served(srv) -> dict[str, str]:
    """name -> the bundle hash it serves, as the index says."""
    return {e["name"]: e["version"] for e in index(srv) if e["state"] == "READY" and "reason" not in e}


def load_and_ignore_the_kill(srv, name: str, path: str) -> None:
    with contextlib.suppress(OSError):  # the server is killed while it answers
        load(srv, name, path)


def tar_of(members: dict[str, bytes], link: str | None = None) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
        if link:
            info = tarfile.TarInfo(link)
            info.type, info.linkname = tarfile.SYMTYPE, "/etc/passwd"
            tar.addfile(info)
    return buf.getvalue()


def bundle_files(path: Path, prefix: str = "") -> dict[str, bytes]:
    return {prefix + f.name: f.read_bytes() for f in sorted(path.iterdir())}


class Actor(threading.Thread):
    """A robot acting at 100 Hz through the real client, the same observation each time."""

    def __init__(self, srv, robot_id: str, reply_key: str) -> None:
        super().__init__(daemon=True)
        self.session = open_session([srv.zenoh_endpoint])
        self.client = ActClient(self.session, robot_id, timeout=0.1, reply_key=reply_key)
        self.results: list[tuple[bool, int, bytes]] = []
        self.halt = threading.Event()

    def run(self) -> None:
        next_at = time.monotonic()
        while not self.halt.is_set():
            r = self.client.act(OBS)
            self.results.append((r.fresh, r.version, r.action.tobytes()))
            next_at += 0.01
            time.sleep(max(0.0, next_at - time.monotonic()))

    def finish(self) -> None:
        self.halt.set()
        self.join(5)
        self.client.close()
        self.session.close()


def test_load_and_unload_while_four_robots_act_at_100_hz(server, bundle_dir) -> None:
    v1, v2 = bundle_digest(bundle_dir / "tiny-v1"), bundle_digest(bundle_dir / "tiny-v2")
    keys = {rid: server.client.register(rid, "tiny")["reply_key"] for rid in ("r1", "r2", "r3")}
    keys["r0"] = server.client.adapt("r0", [tiny_demo(1)])["reply_key"]
    actors = [Actor(server, rid, key) for rid, key in sorted(keys.items())]
    start = time.monotonic()
    for a in actors:
        a.start()
    try:
        assert wait_until(lambda: all(len(a.results) >= 50 for a in actors), timeout=10)
        status, got = load(server, "tiny", "tiny-v2")
        assert status == 200 and (got["version"], got["replaced"]) == (v2, v1), got
        assert got["robots_on_older_bundles"] == ["r0", "r1", "r2", "r3"]
        assert load_tar(server, "spare", tar_of(bundle_files(bundle_dir / "tiny-v1", "b/")))[0] == 200
        assert unload(server, "spare")[0] == 200
        status, got = unload(server, "tiny")
        assert (status, got["error"]) == (409, "model_in_use") and "r0" in got["detail"]
        counts = {a: len(a.results) for a in actors}
        assert wait_until(lambda: all(len(a.results) >= counts[a] + 50 for a in actors), timeout=10)
    finally:
        for a in actors:
            a.finish()
    elapsed = time.monotonic() - start
    assert elapsed < 15
    for a in actors:
        fresh = [r for r in a.results if r[0]]
        assert len(fresh) == len(a.results), (a.client.robot_id, a.client.stats.misses)
        assert len({r[2] for r in a.results}) == 1  # the same policy before, during and after the loads
    assert {r[1] for r in actors[0].results} == {1}
    assert [server.client.robot(r)["bundle"] for r in ("r0", "r1")] == [v1, v1]
    assert server.client.register("r4", "tiny")["bundle"] == v2  # a new robot gets the new bundle
    status, got = post(server, "/robots/r1", json.dumps({"model": "tiny", "rebind": True}).encode(), JSON, method="PUT")
    assert status == 200 and (got["bundle"], got["version"]) == (v2, 0), got
    assert server.client.adapt("r2", [tiny_demo(2)])["version"] == 1 and server.client.robot("r2")["bundle"] == v2
    older = [e for e in index(server) if e.get("version") == v1]
    assert older and older[0]["robots"] == ["r0", "r3"] and "older bundle" in older[0]["reason"], older
    feed = post(server, "/ui/live", None, None, method="GET")[1]
    assert {(m["name"], m["bundle"]) for m in feed["server"]["models"]} == {("tiny", v2)}


DAMAGED = {
    "truncated": "weights.safetensors: not a safetensors file",
    "mismatch": "weights.safetensors: shapes disagree with the spec",
    "other-onnx": "hierarchy.onnx: its actions differ from the weights'",
}


@pytest.mark.parametrize("name", sorted(DAMAGED))
def test_a_damaged_bundle_is_refused_and_nothing_changes(server, bundle_dir, name) -> None:
    before, robots = served(server), server.client.robots()
    status, got = load(server, "tiny", name)
    assert (status, got["error"]) == (400, "bad_bundle") and DAMAGED[name] in got["detail"], got
    status, got = load_tar(server, "tiny", tar_of(bundle_files(bundle_dir / name)))
    assert (status, got["error"]) == (400, "bad_bundle") and DAMAGED[name] in got["detail"], got
    assert served(server) == before and server.client.robots() == robots


UNSAFE_TARS = {
    "absolute": ({"/spec.json": b"{}"}, None, "an absolute path"),
    "dotdot": ({"../spec.json": b"{}"}, None, "'..'"),
    "link": ({}, "spec.json", "a link"),
    "extra file": ({"weights.pkl": b"\x80\x04"}, None, "not one of the bundle's files"),
    "missing": ({"spec.json": b"{}"}, None, "lacks"),
}


@pytest.mark.parametrize("case", sorted(UNSAFE_TARS))
def test_an_unsafe_tar_is_refused(server, bundle_dir, case) -> None:
    members, link, message = UNSAFE_TARS[case]
    files = {**bundle_files(bundle_dir / "tiny-v2"), **members} if case not in ("missing",) else members
    before = served(server)
    status, got = load_tar(server, "tiny", tar_of(files, link))
    assert (status, got["error"]) == (400, "bad_tar") and message in got["detail"], got
    status, got = load_tar(server, "tiny", b"not a tar at all" * 10)
    assert (status, got["error"]) == (400, "bad_tar")
    assert served(server) == before


def test_paths_outside_the_bundle_dir_are_refused(server) -> None:
    for path, code in (("../bundles", "bad_path"), ("/etc", "bad_path"), ("no-such", "bundle_not_found")):
        status, got = load(server, "tiny", path)
        assert got["error"] == code and status in (404, 422), (path, got)


def test_concurrent_loads_of_one_name_end_consistent(server, bundle_dir) -> None:
    results: list[tuple[int, dict]] = []
    threads = [
        threading.Thread(target=lambda p=p: results.append(load(server, "twin", p)))
        for p in ["tiny-v1", "tiny-v2"] * 3
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert [s for s, _ in results] == [200] * 6, results
    record = json.loads((server.state_dir / "models.json").read_text())["models"]
    assert served(server)["twin"] == record["twin"] in {bundle_digest(bundle_dir / d) for d in ("tiny-v1", "tiny-v2")}
    assert unload(server, "twin")[0] == 200 and "twin" not in served(server)


@pytest.mark.parametrize("token", [None, "wrong-token"])
def test_every_repository_route_needs_the_token(server, token) -> None:
    for path in ("/v2/repository/index", "/v2/repository/models/tiny/load", "/v2/repository/models/tiny/unload"):
        status, got = post(server, path, b"{}", JSON, token)
        assert (status, got["error"]) == (401, "unauthorized"), path


def test_a_restart_keeps_the_loaded_set_and_a_kill_mid_load_the_old_one(bundle_dir, tmp_path) -> None:
    (tmp_path / "s").mkdir()
    v1, v2 = bundle_digest(bundle_dir / "tiny-v1"), bundle_digest(bundle_dir / "tiny-v2")
    extra = ["--bundle-dir", str(bundle_dir)]
    srv = ServerProcess([f"tiny={bundle_dir / 'tiny-v1'}", f"spare={bundle_dir / 'tiny-v2'}"], tmp_path / "s", extra)
    srv.wait_ready()
    try:
        key = srv.client.adapt("old", [tiny_demo(3)], model="tiny")["reply_key"]
        session = open_session([srv.zenoh_endpoint])
        before = ActClient(session, "old", timeout=1.0, reply_key=key).act(OBS).action
        session.close()
        assert load(srv, "tiny", "tiny-v2")[0] == 200 and unload(srv, "spare")[0] == 200
        srv.restart()
        assert served(srv) == {"tiny": v2} and srv.client.robot("old")["bundle"] == v1
        session = open_session([srv.zenoh_endpoint])
        after = ActClient(session, "old", timeout=1.0, reply_key=key).act(OBS)
        session.close()
        assert after.version == 1
        np.testing.assert_allclose(after.action, before, atol=ACROSS_RESTART)
        loading = threading.Thread(target=load_and_ignore_the_kill, args=(srv, "tiny", "tiny-v1"), daemon=True)
        loading.start()
        srv.stop(signal.SIGKILL)  # somewhere in the load, or before or after it
        srv.start().wait_ready()
        assert served(srv)["tiny"] in (v1, v2)
        assert not list((tmp_path / "s" / "bundles").glob(".staging-*"))
    finally:
        srv.stop()
