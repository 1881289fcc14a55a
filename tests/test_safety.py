"""Safe next to hardware: never a NaN action, and no single bad input or file takes the robots down.

Each group reproduces the failures found against `dmil-server` with the shipped bundles (A: demos that poisoned a
robot, B: observations that gave NaN actions, C: state files that stopped start-up, D: lifecycle races, E: 500s
where a 4xx was due, F: limits that did not hold), asserts the documented status and code, that the robot's
serving version and actions are unchanged, and that a restart serves every other robot. Real uvicorn, Zenoh,
MuJoCo and bundles; loopback only.
"""

from __future__ import annotations

import io
import json
import re
import shutil
import threading
import time
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest
import server_harness  # raw_http, request_head: requests written by hand (limits)
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from safetensors.torch import load_file, save_file
from server_harness import ServerProcess, act_err, act_ok, http, multipart, npz_bytes, post, raw_act

from dmil_deploy.algo.config import make_config
from dmil_deploy.client import open_session
from dmil_deploy.deploy.adaptation import adapt
from dmil_deploy.deploy.bundle import initialised_bundle, load_bundle
from dmil_deploy.deploy.hierarchy_policy import meta_trained_policy
from dmil_deploy.embodiments import PANDA_ROBOSUITE, generic
from dmil_deploy.settings import AdaptSettings, InputError

pytestmark = [pytest.mark.server, pytest.mark.sim]

ROOT = Path(__file__).resolve().parents[1]
ML45, PANDA = str(ROOT / "bundles" / "metaworld-ml45"), str(ROOT / "bundles" / "panda")
KITCHEN = str(ROOT / "bundles" / "kitchen")
JSON = "application/json"


def adapt_body(robot_id: str, obs, act, **extra) -> bytes:
    demo = {"observations": np.asarray(obs).tolist(), "actions": np.asarray(act).tolist()}
    return json.dumps({"robot_id": robot_id, "demonstrations": [demo], **extra}).encode()


def adaptations(server, outcome: str) -> int:
    text = http(server, "/metrics")[1].decode()
    match = re.search(rf'dmil_adaptations_total{{outcome="{outcome}"}} (\d+)', text)
    return int(match[1]) if match else 0


def snapshot(session, robot_id: str, obs: np.ndarray) -> tuple[np.ndarray, int]:
    action, meta = act_ok(session, robot_id, obs)
    return action, meta["version"]


# A restart measures again which act backend is fastest (numpy, onnxruntime or torch); they agree to ~1e-7.
ACROSS_RESTART = 1e-5


def assert_unchanged(
    session, robot_id: str, obs: np.ndarray, before: tuple[np.ndarray, int], atol: float = 0.0
) -> None:
    """The robot serves the same version and action (bit for bit within one server process)."""
    action, version = snapshot(session, robot_id, obs)
    assert version == before[1]
    np.testing.assert_allclose(action, before[0], rtol=0, atol=atol)


# ---------------------------------------------------------------------------------------------------- A: demos


@pytest.fixture(scope="module")
def mw_demo():
    """One real Meta-world demonstration of door-unlock-v3 (an ML45 meta-test task), by the scripted expert."""
    from dmil_deploy.envs.registry import simulator
    from dmil_deploy.envs.rollout import expert_demos

    adapter = simulator("metaworld").make_adapter("door-unlock-v3")
    demos, _, _ = expert_demos(adapter, range(123, 124), 1, 0.1, 10)
    adapter.close()
    assert len(demos) == 1 and len(demos[0]) >= 50
    return demos[0]


def rotate_obj2_about_z(obs: np.ndarray, degrees: float) -> np.ndarray:
    """obj2_quat (channels 14-17, w x y z; all zero when the task has no second object, read as the identity)
    pre-multiplied by a rotation about z: a valid unit quaternion."""
    half = np.radians(degrees) / 2
    qw, qz = np.cos(half), np.sin(half)
    out = obs.copy()
    quat = obs[:, 14:18].astype(np.float64)
    quat[np.linalg.norm(quat, axis=1) == 0] = (1.0, 0.0, 0.0, 0.0)
    w, x, y, z = quat.T
    out[:, 14], out[:, 15], out[:, 16], out[:, 17] = qw * w - qz * z, qw * x - qz * y, qw * y + qz * x, qw * z + qz * w
    return out


def set_value(obs: np.ndarray, step: int, channel: int, value: float) -> np.ndarray:
    out = obs.copy()
    out[step, channel] = value
    return out


POISON = {
    "one value in obj2_quat[1]": lambda o: set_value(o, 50, 15, 0.3),
    "every dimension shifted by 0.2": lambda o: o + 0.2,
    "second object rotated 30 degrees about z": lambda o: rotate_obj2_about_z(o, 30.0),
    "channel 0 at 3.0 at every step": lambda o: np.where(np.arange(o.shape[1]) == 0, 3.0, o),
}


@pytest.fixture(scope="module")
def mw_server(tmp_path_factory):
    state = tmp_path_factory.mktemp("safety-mw")
    srv = ServerProcess([ML45, PANDA], state / "s").wait_ready()
    yield srv
    srv.stop()


@pytest.mark.outcome
def test_a_unusual_demos_are_refused_or_adapt_finitely_and_nothing_bad_is_installed(mw_server, mw_demo) -> None:
    srv, d = mw_server, mw_demo
    c = srv.client
    c.adapt("arm-a", [d], model="metaworld-ml45")
    c.register("arm-a-bystander", model="metaworld-ml45")
    session = open_session([srv.zenoh_endpoint])
    probe = d.observations[10]
    before, ok = snapshot(session, "arm-a", probe), adaptations(srv, "ok")
    for name, poison in POISON.items():
        status, got = post(srv, "/adapt", adapt_body("arm-a", poison(d.observations), d.actions), JSON)
        assert (status, got["error"]) == (422, "out_of_range"), (name, got)
        assert "obj2_quat" in got["detail"] or "hand_pos[0]" in got["detail"], got
        assert_unchanged(session, "arm-a", probe, before)
    assert (
        "15 (obj2_quat[1]) = 0.3 at step 50"
        in post(
            srv, "/adapt", adapt_body("arm-a", POISON["one value in obj2_quat[1]"](d.observations), d.actions), JSON
        )[1]["detail"]
    )
    # Within the limits but every value at the upper one, one step at the largest lr: the sub-skills' loss rises
    # ~1e15-fold (1e7-1e17 over demos, seeds, bundles and thread counts; the guard refuses above 10-fold). One step
    # leaves no room for chaos: many steps at this lr end either way (dead units give a finite loss) depending on the
    # order of float sums, so no test relies on them.
    lim = load_bundle(ML45).limits
    wild = np.tile(lim.obs_high, (60, 1)).astype(np.float32)
    wild_act = np.random.default_rng(0).uniform(-1, 1, size=(60, 4)).astype(np.float32)
    status, got = post(srv, "/adapt", adapt_body("arm-a", wild, wild_act, settings={"lr": 1.0, "steps": 1}), JSON)
    assert (status, got["error"]) == (422, "diverged") and "nothing installed" in got["detail"], got
    assert_unchanged(session, "arm-a", probe, before)
    assert adaptations(srv, "refused") == 1 and adaptations(srv, "ok") == ok
    # an unusual demo inside the limits adapts, finitely, and the report names what was outside the range
    edge = d.observations.copy()
    edge[:, 0] = lim.obs_high[0]
    out = c.adapt("arm-a", [type(d)(edge, d.actions)])
    assert out["version"] == 2 and out["report"]["outside_training_range"] == ["hand_pos[0]"]
    action, version = snapshot(session, "arm-a", probe)
    assert version == 2 and np.isfinite(action).all() and np.abs(action).max() <= 1.0
    assert {r["robot_id"]: r["state"] for r in c.robots()} == {"arm-a": "serving", "arm-a-bystander": "serving"}
    session.close()
    srv.restart()  # serves both robots as they were
    session = open_session([srv.zenoh_endpoint])
    np.testing.assert_allclose(snapshot(session, "arm-a", probe)[0], action, rtol=0, atol=ACROSS_RESTART)
    assert snapshot(session, "arm-a-bystander", probe)[1] == 0
    session.close()


def test_a_spec_replies_carry_the_observation_range_and_limits(mw_server) -> None:
    mw_server.client.register("arm-spec-a", model="panda")
    session = open_session([mw_server.zenoh_endpoint])
    from dmil_deploy.client import ActClient

    spec = ActClient(session, "arm-spec-a", spec_timeout=2, unsigned=True).spec
    session.close()
    for s in (spec, mw_server.client.spec("arm-spec-a")):
        low, high = np.array(s["obs_limits"]["low"]), np.array(s["obs_limits"]["high"])
        assert len(low) == s["obs_dim"] == PANDA_ROBOSUITE.obs_dim and (low <= np.array(s["obs_bounds"]["low"])).all()
        assert (high >= np.array(s["obs_bounds"]["high"])).all()


# ---------------------------------------------------------------------------------------------------- B: acts


def random_finite_float32(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    """Random bit patterns, re-drawn where they are NaN or inf: every finite float32 is possible."""
    bits = rng.integers(0, 2**32, size=(n, dim), dtype=np.uint64).astype(np.uint32).view(np.float32)
    while not np.isfinite(bits).all():
        bad = ~np.isfinite(bits)
        bits[bad] = rng.integers(0, 2**32, size=int(bad.sum()), dtype=np.uint64).astype(np.uint32).view(np.float32)
    return bits


@pytest.mark.parametrize(
    ("model", "obs_dim", "act_dim"), [("metaworld-ml45", 39, 4), ("panda", PANDA_ROBOSUITE.obs_dim, 7)]
)
def test_b_acts_are_finite_and_in_bounds_for_every_finite_observation(mw_server, model, obs_dim, act_dim) -> None:
    robot = f"arm-b-{model}"
    mw_server.client.register(robot, model=model)
    bounds = load_bundle(ML45 if model == "metaworld-ml45" else PANDA)
    session = open_session([mw_server.zenoh_endpoint])
    huge = np.zeros(obs_dim, np.float32)
    huge[3] = 3.4e38
    cases = [huge, np.full(obs_dim, 1e38, np.float32), np.full(obs_dim, -3.4e38, np.float32)]
    cases += list(random_finite_float32(np.random.default_rng(1), 150, obs_dim))
    for obs in cases:
        action, _ = act_ok(session, robot, obs)
        assert action.shape == (act_dim,) and np.isfinite(action).all(), obs
        assert (action >= bounds.act_low).all() and (action <= bounds.act_high).all()
    assert act_err(session, robot, np.full(obs_dim, np.inf, "<f4").tobytes())["error"] == "non_finite"
    session.close()


@pytest.mark.parametrize("path", [ML45, PANDA, KITCHEN])
def test_b_property_every_backend_acts_finitely_on_random_finite_observations(path) -> None:
    bundle = load_bundle(path)
    policies = [meta_trained_policy(bundle, backend) for backend in ("numpy", "onnxruntime", "torch")]
    finite32 = st.floats(width=32, allow_nan=False, allow_infinity=False)

    @settings(max_examples=70, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(arrays(np.float32, bundle.obs_dim, elements=finite32))
    def check(obs: np.ndarray) -> None:
        for policy in policies:
            action, _ = policy.act(obs)
            assert np.isfinite(action).all() and (action >= bundle.act_low).all() and (action <= bundle.act_high).all()

    check()


# ---------------------------------------------------------------------------------------------------- small bundle


@pytest.fixture(scope="module")
def tiny_bundle(tmp_path_factory) -> str:
    cfg = make_config("synthetic", hidden=16, depth=2, adapt={"steps": 20, "lr": 0.05})
    return str(initialised_bundle(tmp_path_factory.mktemp("tiny") / "tiny", cfg, generic(3, 2), obs_bound=1.0))


def tiny_demo(seed: int = 0, steps: int = 30) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (steps, 3)).astype(np.float32), rng.uniform(-0.5, 0.5, (steps, 2)).astype(np.float32)


@pytest.mark.outcome
def test_property_adaptation_never_installs_a_non_finite_policy(tiny_bundle) -> None:
    bundle = load_bundle(tiny_bundle)
    lim = bundle.limits
    finite32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
    in_limits = st.floats(-1.5, 1.5, width=32)

    outcomes: list[str] = []

    @settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(
        st.integers(2, 40).flatmap(
            lambda t: st.tuples(
                arrays(np.float32, (t, 3), elements=in_limits) | arrays(np.float32, (t, 3), elements=finite32),
                arrays(np.float32, (t, 2), elements=st.floats(-1, 1, width=32)),
            )
        ),
        st.sampled_from([0.05, 0.5, 1.0]),
    )
    def check(demo, lr) -> None:
        try:
            policy = adapt(bundle, [demo], AdaptSettings(lr=lr, steps=20))
        except InputError as err:
            assert err.code in {"out_of_range", "diverged"}, err
            outcomes.append(err.code)
            return
        outcomes.append("installed")
        weights = [*policy.params.high.values(), *policy.params.skills.values()]
        assert all(bool(torch.isfinite(w).all()) for w in weights)
        for obs in (demo[0][0], lim.obs_high * 1e30, np.full(3, -3.4e38, np.float32)):
            action, _ = policy.act(np.asarray(obs, np.float32))
            assert np.isfinite(action).all() and (np.abs(action) <= 1.0).all()

    check()
    assert "installed" in outcomes, outcomes  # the property was exercised on adaptations that went through


@pytest.fixture(scope="module")
def tiny_server(tiny_bundle, tmp_path_factory):
    state = tmp_path_factory.mktemp("safety-tiny") / "s"
    srv = ServerProcess([tiny_bundle], state, extra=["--max-body-mb", "1", "--body-timeout-s", "1"]).wait_ready()
    srv.client.adapt("bystander", [tiny_demo(9)])
    yield srv
    srv.stop()


# ---------------------------------------------------------------------------------------------------- C: state files


def corrupt_state(robots: Path) -> dict[str, str]:
    """Copies of the good robot, each broken one way; returns robot id -> a word its failure reason contains."""

    def copy(name: str, meta_edit=None) -> Path:
        d = robots / name
        shutil.copytree(robots / "good", d)
        meta = json.loads((d / "robot.json").read_text())
        meta["robot_id"] = name
        if meta_edit:
            meta_edit(meta)
        (d / "robot.json").write_text(json.dumps(meta))
        return d

    copy("truncated").joinpath("v1.safetensors").write_bytes((robots / "good" / "v1.safetensors").read_bytes()[:300])
    copy("garbage").joinpath("robot.json").write_bytes(b"\x00{garbage")
    copy("empty").joinpath("robot.json").write_bytes(b"")
    copy("empty-object").joinpath("robot.json").write_text("{}")
    copy("missing-version", lambda m: (m.update(version=2), m["history"].append({**m["history"][0], "version": 2})))
    (copy("weights-deleted") / "v1.safetensors").unlink()
    shutil.copy(Path(PANDA) / "weights.safetensors", copy("other-model") / "v1.safetensors")
    nan = copy("nan-weights")
    tensors = load_file(str(nan / "v1.safetensors"))
    next(iter(tensors.values()))[0] = float("nan")
    save_file(tensors, str(nan / "v1.safetensors"))
    copy("escape", lambda m: m.update(robot_id="../../escape"))
    outside = robots.parent.parent / "outside"
    shutil.copytree(robots / "good", outside)
    (robots / "linked").symlink_to(outside, target_is_directory=True)
    return {
        "truncated": "v1.safetensors",
        "garbage": "not valid JSON",
        "empty": "not valid JSON",
        "empty-object": "robot.json names robot None",
        "missing-version": "missing",
        "weights-deleted": "missing",
        "other-model": "cannot be served with model",
        "nan-weights": "NaN",
        "escape": "../../escape",
        "linked": "outside the state directory",
    }


def test_c_a_robot_with_bad_state_is_set_aside_and_every_other_robot_is_served(mw_demo, tmp_path) -> None:
    (tmp_path / "state").mkdir()
    state = tmp_path / "state" / "s"
    srv = ServerProcess([ML45], state).wait_ready()
    probe = mw_demo.observations[20]
    try:
        srv.client.adapt("good", [mw_demo])
        s = open_session([srv.zenoh_endpoint])
        good = snapshot(s, "good", probe)
        s.close()
    finally:
        srv.stop()
    broken = corrupt_state(state / "robots")
    srv = ServerProcess([ML45], state).wait_ready()
    try:
        robots = {r["robot_id"]: r for r in srv.client.robots()}
        assert robots["good"]["state"] == "serving" and robots["good"]["version"] == 1
        s = open_session([srv.zenoh_endpoint])
        assert_unchanged(s, "good", probe, good, ACROSS_RESTART)
        for robot_id, reason in broken.items():
            assert robots[robot_id]["state"] == "failed" and reason in robots[robot_id]["reason"], robots[robot_id]
            assert srv.client.robot(robot_id)["state"] == "failed"
            assert act_err(s, robot_id, probe.astype("<f4").tobytes())["error"] == "robot_failed"
            status, got = post(srv, f"/robots/{robot_id}", b"", None, method="PUT")
            assert (status, got["error"]) == (409, "robot_failed")
            status, got = post(srv, "/adapt", adapt_body(robot_id, mw_demo.observations, mw_demo.actions), JSON)
            assert (status, got["error"]) == (409, "robot_failed")
        assert "set aside" in srv.output()
        for robot_id in ("truncated", "escape", "linked"):
            assert srv.client.delete(robot_id) == {"deleted": robot_id}
            assert raw_act(s, robot_id, probe.astype("<f4").tobytes()) == []
        assert (state.parent / "outside" / "robot.json").is_file()  # the link was removed, not its target
        s.close()
        srv.restart()
        robots = {r["robot_id"]: r for r in srv.client.robots()}
        assert set(robots) == {"good"} | set(broken) - {"truncated", "escape", "linked"}
        s = open_session([srv.zenoh_endpoint])
        assert_unchanged(s, "good", probe, good, ACROSS_RESTART)
        s.close()
    finally:
        srv.stop()


# ---------------------------------------------------------------------------------------------------- D: races


def race(first, second, offset_s: float) -> tuple:
    out: list = [None, None]

    def run(i, fn, delay):
        time.sleep(delay)
        out[i] = fn()

    threads = [
        threading.Thread(target=run, args=(0, first, 0.0)),
        threading.Thread(target=run, args=(1, second, offset_s)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    return tuple(out)


def consistent(srv: ServerProcess, state: Path, robot_id: str) -> None:
    """What the server says about a robot is what its state directory holds."""
    status, got = http(srv, f"/robots/{robot_id}")
    got = json.loads(got)
    d = state / "robots" / robot_id
    if status == 404:
        assert not d.exists(), f"{robot_id} is deleted but {sorted(p.name for p in d.iterdir())} remain"
        return
    meta = json.loads((d / "robot.json").read_text())
    assert meta["version"] == got["version"] and meta["stopped"] == got["stopped"]
    assert meta["version"] == 0 or (d / f"v{meta['version']}.safetensors").is_file()


def test_d_lifecycle_operations_of_one_robot_never_interleave_badly(tiny_bundle, tmp_path) -> None:
    state = tmp_path / "s"
    srv = ServerProcess([tiny_bundle], state).wait_ready()
    obs, act = tiny_demo(1)
    slow = adapt_body("x", obs, act, settings={"steps": 300})
    rng = np.random.default_rng(0)
    try:
        srv.client.adapt("bystander", [tiny_demo(2)])
        for i in range(8):
            srv.client.adapt("x", [tiny_demo(3)])
            offset = float(rng.uniform(0, 0.018))
            rb, de = race(
                lambda: post(srv, "/robots/x/rollback", b'{"version": 1}', JSON)[0],
                lambda: post(srv, "/robots/x", None, None, method="DELETE")[0],
                offset,
            )
            assert rb in (200, 404, 409) and de in (200, 409), (rb, de)
            consistent(srv, state, "x")
            ad, de = race(
                lambda: post(srv, "/adapt", slow, JSON)[0],
                lambda: post(srv, "/robots/x", None, None, method="DELETE")[0],
                float(rng.uniform(0, 0.05)) if i % 2 else 0.3,
            )
            assert ad in (200, 404, 409) and de in (200, 404, 409), (ad, de)
            consistent(srv, state, "x")
            srv.client.register("x")
            ad, stop = race(
                lambda: post(srv, "/adapt", slow, JSON)[0],
                lambda: post(srv, "/robots/x/stop", b"", None)[0],
                float(rng.uniform(0, 0.05)),
            )
            assert (ad, stop) == (200, 200)
            consistent(srv, state, "x")
            assert srv.client.robot("x")["state"] == "stopped"
            srv.client.delete("x")
        srv.client.adapt("x", [tiny_demo(4)])
        srv.restart()
        robots = srv.client.robots()
        assert {r["robot_id"]: r["state"] for r in robots} == {"bystander": "serving", "x": "serving"}
    finally:
        srv.stop()


# ---------------------------------------------------------------------------------------------------- E: 4xx, not 500


def npz_member(name: str, data: bytes) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr(name, data)
    return buf.getvalue()


def lying_npy() -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": (10**10, 39)})
    return buf.getvalue() + bytes(64)


def hdf5(build) -> bytes:
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        build(f)
    return buf.getvalue()


def h5_demo(f, obs=None, act=None) -> None:
    g = f.create_group("data/demo_0")
    g["actions"] = np.zeros((10, 2), np.float32) if act is None else act
    g["obs/state"] = np.zeros((10, 3), np.float32) if obs is None else obs


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def adapt_json(**fields) -> bytes:
    obs, act = tiny_demo(5)
    demo = {"observations": obs.tolist(), "actions": act.tolist()}
    return json.dumps({"robot_id": "e1", "demonstrations": [demo], **fields}).encode()


DIGITS = "7" * 5000
BIG_INT = b'{"robot_id": "e1", "x": ' + DIGITS.encode() + b"}"
BIG_STEPS = b'{"robot_id": "e1", "settings": {"steps": ' + DIGITS.encode() + b"}}"
E_JSON = {  # case: (method, path, body, status, code)
    "model {} in PUT": ("PUT", "/robots/e1", b'{"model": {}}', 422, "bad_request"),
    "model [] in PUT": ("PUT", "/robots/e1", b'{"model": []}', 422, "bad_request"),
    "model {} in /adapt": ("POST", "/adapt", adapt_json(model={}), 422, "bad_request"),
    "model [] in /adapt": ("POST", "/adapt", adapt_json(model=[]), 422, "bad_request"),
    "5000-digit integer": ("POST", "/adapt", BIG_INT, 422, "bad_json"),
    "5000-digit steps": ("POST", "/adapt", BIG_STEPS, 422, "bad_json"),
    "deep nesting": ("POST", "/adapt", b"[" * 100000, 422, "bad_json"),
    "deep nesting in PUT": ("PUT", "/robots/e1", b"[" * 100000, 422, "bad_json"),
    "unknown route": ("GET", "/nowhere", None, 404, "not_found"),
    "wrong method": ("DELETE", "/adapt", None, 405, "method_not_allowed"),
    "rollback with a text version": ("POST", "/robots/bystander/rollback", b'{"version": "one"}', 422, "bad_request"),
}
ZEROS_OBS, ZEROS_ACT = np.zeros((5, 3), np.float32), np.zeros((5, 2), np.float32)
E_FILES = {  # case: (filename, content, status, code)
    "npz header claims 1e10 rows": ("d.npz", npz_member("observations.npy", lying_npy()), 422, "malformed_npz"),
    "npz key observations_²": (
        "d.npz", npz_bytes(**{"observations_²": ZEROS_OBS, "actions_²": ZEROS_ACT}), 422, "malformed_npz"
    ),
    "npz key of 5000 digits": (
        "d.npz", npz_bytes(**{f"observations_{DIGITS}": ZEROS_OBS, f"actions_{DIGITS}": ZEROS_ACT}), 422,
        "malformed_npz",
    ),
    "npz member not a .npy": ("d.npz", npz_member("observations.npy", b"hello, not numpy"), 422, "malformed_npz"),
    "plain .npy named .npz": ("d.npz", npy_bytes(ZEROS_OBS), 422, "malformed_npz"),
    "hdf5 rows differ": ("d.hdf5", hdf5(lambda f: h5_demo(f, act=np.zeros((9, 2), np.float32))), 422, "malformed_hdf5"),
    "hdf5 data a dataset": ("d.hdf5", hdf5(lambda f: f.create_dataset("data", data=np.ones(3))), 422, "malformed_hdf5"),
    "hdf5 demo a dataset": (
        "d.hdf5", hdf5(lambda f: f.create_dataset("data/demo_0", data=np.zeros(3))), 422, "malformed_hdf5"
    ),
    "hdf5 scalar actions": ("d.hdf5", hdf5(lambda f: h5_demo(f, act=np.float32(1.0))), 422, "malformed_hdf5"),
    "hdf5 string observations": ("d.hdf5", hdf5(lambda f: h5_demo(f, obs=np.array([b"a"] * 10))), 422, "bad_dtype"),
    "hdf5 actions a group": (
        "d.hdf5",
        hdf5(lambda f: (f.create_group("data/demo_0/actions"), f.create_group("data/demo_0/obs"))),
        422,
        "malformed_hdf5",
    ),
    "settings nested deeply": ("d.npz", npz_bytes(observations=ZEROS_OBS, actions=ZEROS_ACT), 422, "bad_json"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(E_JSON))
def test_e_malformed_json_bodies_get_a_4xx_with_error_and_detail(tiny_server, case) -> None:
    method, path, body, status, code = E_JSON[case]
    session = open_session([tiny_server.zenoh_endpoint])
    before = snapshot(session, "bystander", np.zeros(3, np.float32))
    got_status, got = post(tiny_server, path, body, JSON if body else None, method=method)
    assert (got_status, got["error"]) == (status, code) and got["detail"], got
    assert_unchanged(session, "bystander", np.zeros(3, np.float32), before)
    session.close()


@pytest.mark.parametrize("case", list(E_FILES))
def test_e_malformed_uploads_get_a_4xx_with_error_and_detail(tiny_server, case) -> None:
    filename, data, status, code = E_FILES[case]
    fields = {"robot_id": "bystander"}
    if case == "settings nested deeply":
        fields["settings"] = "[" * 100000
    body, ctype = multipart(fields, filename, data)
    session = open_session([tiny_server.zenoh_endpoint])
    before = snapshot(session, "bystander", np.zeros(3, np.float32))
    got_status, got = post(tiny_server, "/adapt", body, ctype)
    assert (got_status, got["error"]) == (status, code) and got["detail"], got
    assert_unchanged(session, "bystander", np.zeros(3, np.float32), before)
    session.close()


def test_e_the_openapi_document_describes_every_body(tiny_server) -> None:
    doc = json.loads(http(tiny_server, "/openapi.json")[1])
    adapt_body_doc = doc["paths"]["/adapt"]["post"]["requestBody"]["content"]
    assert set(adapt_body_doc) == {"application/json", "multipart/form-data"}
    assert "file" in adapt_body_doc["multipart/form-data"]["schema"]["properties"]
    assert {"AdaptBody", "DemoBody", "SettingsBody", "RegisterBody", "RollbackBody"} <= set(
        doc["components"]["schemas"]
    )
    assert "requestBody" in doc["paths"]["/robots/{robot_id}/rollback"]["post"]


# ---------------------------------------------------------------------------------------------------- F: limits


def zip_bomb(unpacked: int) -> bytes:
    """An .npz whose observations member inflates to `unpacked` bytes of zeros (a few MB on the wire)."""
    buf = io.BytesIO()
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f4", "fortran_order": False, "shape": (unpacked // 156, 39)}
    )
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z, z.open("observations.npy", "w", force_zip64=True) as f:
        f.write(header.getvalue())
        zeros = bytes(2**24)
        for _ in range(unpacked // len(zeros)):
            f.write(zeros)
    with zipfile.ZipFile(buf, "a") as z:
        z.writestr("actions.npy", b"")
    return buf.getvalue()


def peak_rss_mb(pid: int) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"VmHWM:\s+(\d+) kB", status)[1]) / 1024


def test_f_limits_hold(tiny_server, mw_server) -> None:
    port = tiny_server.http_port
    body = adapt_body("bystander", *tiny_demo(6))
    session = open_session([tiny_server.zenoh_endpoint])
    before = snapshot(session, "bystander", np.zeros(3, np.float32))
    # a body shorter than its Content-Length: answered once the idle timeout (1 s here) passes
    status, got, waited = server_harness.raw_http(port, server_harness.request_head(str(len(body) + 500)), [body])
    assert (status, got["error"]) == (408, "body_timeout") and waited < 5 and "of the" in got["detail"]
    # a huge declared length: answered at once, before any of the body is sent
    status, got, waited = server_harness.raw_http(port, server_harness.request_head("100000000000"), [])
    assert (status, got["error"]) == (413, "too_large") and waited < 2
    # chunked bodies count against the limit too (1 MiB here)
    chunk = b"x" * 65536
    chunks = [f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n"] * 20  # 1.25 MiB
    status, got, _ = server_harness.raw_http(
        port, server_harness.request_head(None, "multipart/form-data; boundary=b", chunked=True), chunks
    )
    assert (status, got["error"]) == (413, "too_large")
    # an id with a final newline is not an id
    status, got = post(tiny_server, "/robots/x%0A", b"", None, method="PUT")
    assert (status, got["error"]) == (422, "bad_robot_id")
    assert_unchanged(session, "bystander", np.zeros(3, np.float32), before)
    session.close()
    # a zip bomb (2.2 GB of zeros in a few MB) against the default 64 MiB limit: refused before it is inflated
    bomb, ctype = multipart({"robot_id": "bomb"}, "demo.npz", zip_bomb(2_200_000_000))
    assert len(bomb) < 16 * 2**20
    status, got = post(mw_server, "/adapt", bomb, ctype)
    assert (status, got["error"]) == (413, "too_large") and "unpacks to" in got["detail"]
    assert peak_rss_mb(mw_server.proc.pid) < 1024
    # and both servers restart serving their robots as they were
    tiny_server.restart()
    session = open_session([tiny_server.zenoh_endpoint])
    assert_unchanged(session, "bystander", np.zeros(3, np.float32), before, ACROSS_RESTART)
    session.close()
    mw_server.restart()
    assert mw_server.client.robots() and all(r["state"] != "failed" for r in mw_server.client.robots())
