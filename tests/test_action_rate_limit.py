"""`dmil-server --max-action-delta`: an optional limit on how much a served action may change from one step to the
next (server/rate_limit.py; docs/deployment.md, "Safety"). Two real dmil-servers on 127.0.0.1 serve one bundle (three
action channels, the third a gripper), one with the limit and one without, and real Zenoh act queries go to both.
The raw actions are the bundle's own policy, computed here: without the limit they are what is served, bit for bit;
with it, each motion channel moves from the robot's last served action toward the raw action by at most delta a step,
the gripper channel is not limited, and /metrics counts the replies the limit changed."""

from __future__ import annotations

import re

import numpy as np
import pytest
from server_harness import ServerProcess, http

from dmil_deploy.algo.config import make_config
from dmil_deploy.client import ActClient, open_session
from dmil_deploy.deploy.bundle import initialised_bundle, load_bundle
from dmil_deploy.deploy.hierarchy_policy import meta_trained_policy
from dmil_deploy.embodiments import generic
from server.cli import main as server_main
from server.rate_limit import RateLimit, parse_max_action_delta

pytestmark = pytest.mark.server

DELTA = 0.05
MOTION, GRIPPER = [0, 1], 2
# two observations (inside the observation limits, +-11) whose raw actions lie far apart: a policy that jumps
OBS_A = np.float32([10.0, -10.0, 10.0])
OBS_B = np.float32([-10.0, 10.0, -10.0])
ROUNDING = 1e-6  # the served action is float32


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> str:
    cfg = make_config("synthetic", hidden=16, depth=2, adapt={"steps": 20, "lr": 0.05})
    emb = generic(3, 3, gripper_channels=(GRIPPER,))
    return str(initialised_bundle(tmp_path_factory.mktemp("rate") / "grip", cfg, emb, obs_bound=1.0))


@pytest.fixture(scope="module")
def raw(bundle):
    """The bundle's unadapted policy, as the servers compute it (numpy backend): observation -> raw action."""
    policy = meta_trained_policy(load_bundle(bundle), "numpy")
    return lambda obs: policy.act(obs)[0]


@pytest.fixture(scope="module")
def servers(bundle, tmp_path_factory):
    root = tmp_path_factory.mktemp("rate-servers")
    plain = ServerProcess([bundle], root / "plain")  # both start at once
    limited = ServerProcess([bundle], root / "limited", extra=["--max-action-delta", str(DELTA)])
    try:
        yield {"plain": plain.wait_ready(), "limited": limited.wait_ready()}
    finally:
        plain.stop()
        limited.stop()


class Robot:
    """A robot of one server: registered, with an ActClient holding its reply key."""

    def __init__(self, server, robot_id: str) -> None:
        self.server, self.robot_id = server, robot_id
        key = server.client.register(robot_id)["reply_key"]
        self.session = open_session([server.zenoh_endpoint])
        self.client = ActClient(self.session, robot_id, timeout=2.0, reply_key=key)

    def act(self, obs: np.ndarray) -> np.ndarray:
        r = self.last = self.client.act(obs)
        assert r.fresh, r.reason
        return r.action.copy()

    def stream(self, observations) -> np.ndarray:
        return np.stack([self.act(o) for o in observations])

    def limited_count(self) -> int:
        text = http(self.server, "/metrics")[1].decode()
        match = re.search(rf'dmil_actions_rate_limited_total{{robot="{self.robot_id}"}} (\d+)', text)
        return int(match[1]) if match else 0

    def close(self) -> None:
        self.client.close()
        self.session.close()


@pytest.fixture
def robot(servers, request):
    made = []

    def make(which: str) -> Robot:
        made.append(Robot(servers[which], f"{which}-{request.node.name[5:40]}"))
        return made[-1]

    yield make
    for r in made:
        r.close()


def expected_stream(raws: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, int]:
    """What the limit serves for these raw actions from `reference`: each motion channel's change clipped to DELTA,
    then to the bounds [-1, 1]; the gripper as it is. And how many of them it changed."""
    out, changed, ref = [], 0, reference.astype(np.float64)
    deltas = np.array([DELTA, DELTA, np.inf])
    for a in raws:
        served = np.clip(np.clip(a.astype(np.float64), ref - deltas, ref + deltas), -1, 1).astype(np.float32)
        changed += not np.array_equal(served, a)
        out.append(served)
        ref = served.astype(np.float64)
    return np.stack(out), changed


def test_the_observations_make_the_raw_policy_jump(raw) -> None:
    """The premise of the tests below: between OBS_A and OBS_B every channel's raw action moves by several deltas."""
    jump = np.abs(raw(OBS_A) - raw(OBS_B))
    assert (jump > 4 * DELTA).all(), jump


def test_without_the_limit_the_raw_actions_are_served(robot, raw) -> None:
    r = robot("plain")
    observations = [OBS_A, OBS_B] * 6 + [OBS_B] * 4
    served = r.stream(observations)
    np.testing.assert_array_equal(served, np.stack([raw(o) for o in observations]))
    assert np.abs(np.diff(served[:, MOTION], axis=0)).max() > 4 * DELTA  # it does jump
    assert r.limited_count() == 0


def test_consecutive_actions_never_differ_by_more_than_delta(robot, raw) -> None:
    """Alternating two observations whose raw actions lie far apart: each served motion channel moves by at most
    delta a step, starting from the hold action (all zeros) of a robot just registered; the gripper follows the raw
    action at once; the served actions stay within the bounds."""
    r = robot("limited")
    observations = [OBS_A, OBS_B] * 15
    raws = np.stack([raw(o) for o in observations])
    served = r.stream(observations)

    steps = np.abs(np.diff(np.vstack([np.zeros(3, np.float32), served]), axis=0))
    assert steps[:, MOTION].max() <= DELTA + ROUNDING, steps[:, MOTION].max()
    np.testing.assert_array_equal(served[:, GRIPPER], raws[:, GRIPPER])
    assert (np.abs(served) <= 1).all()
    want, changed = expected_stream(raws, np.zeros(3, np.float32))
    np.testing.assert_allclose(served, want, rtol=0, atol=ROUNDING)
    assert r.limited_count() == changed == len(observations)  # the raw policy jumps by more than delta every step


def test_the_limited_stream_moves_toward_the_target_in_steps_of_delta(robot, raw) -> None:
    """One observation again and again: each motion channel walks from rest to the raw action in steps of exactly
    delta, then stays on it; only the steps that the limit shortened are counted."""
    r = robot("limited")
    target = raw(OBS_B)
    n = int(np.ceil(np.abs(target[MOTION]).max() / DELTA)) + 3
    served = r.stream([OBS_B] * n)
    for c in MOTION:
        k = int(np.ceil(abs(float(target[c])) / DELTA))  # steps to reach it
        walk = np.sign(target[c]) * DELTA * np.arange(1, k)
        np.testing.assert_allclose(served[: k - 1, c], walk, rtol=0, atol=ROUNDING)
        np.testing.assert_array_equal(served[k - 1 :, c], target[c])  # reached, and kept
    np.testing.assert_array_equal(served[-1], target)
    assert r.limited_count() == int(np.ceil(np.abs(target[MOTION]).max() / DELTA)) - 1


def test_stop_resume_rollback_and_adaptation(robot, raw) -> None:
    """A stop is served at once (the hold action, never limited); after resume the motion starts again from rest; an
    adaptation or a rollback switches versions while the robot moves, and the new version's first action is limited
    from the last one served."""
    r = robot("limited")
    target = raw(OBS_B)
    settle = int(np.ceil(2.0 / DELTA)) + 2  # enough steps to reach any action from any other within [-1, 1]
    r.stream([OBS_B] * settle)
    np.testing.assert_array_equal(r.act(OBS_B), target)

    r.server.client.stop(r.robot_id)
    stopped = r.client.act(OBS_B)
    assert stopped.stopped and stopped.fresh
    np.testing.assert_array_equal(stopped.action, [0.0, 0.0, target[GRIPPER]])  # zero motion, gripper kept
    r.server.client.resume(r.robot_id)
    first = r.act(OBS_B)
    np.testing.assert_allclose(first[MOTION], np.clip(target[MOTION], -DELTA, DELTA), rtol=0, atol=ROUNDING)
    assert first[GRIPPER] == target[GRIPPER]
    r.stream([OBS_B] * settle)
    r.server.client.stop(r.robot_id)
    r.server.client.resume(r.robot_id)  # no query while stopped: still from rest
    np.testing.assert_allclose(r.act(OBS_B)[MOTION], np.clip(target[MOTION], -DELTA, DELTA), rtol=0, atol=ROUNDING)
    r.stream([OBS_B] * settle)

    rng = np.random.default_rng(0)
    demo = (rng.uniform(-1, 1, (30, 3)).astype(np.float32), rng.uniform(-0.9, 0.9, (30, 3)).astype(np.float32))
    assert r.server.client.adapt(r.robot_id, [demo])["version"] == 1
    last = r.act(OBS_B)
    adapted = r.stream([OBS_A, OBS_B] * 4)
    assert r.last.version == 1
    steps = np.abs(np.diff(np.vstack([last, adapted]), axis=0))
    assert steps[:, MOTION].max() <= DELTA + ROUNDING

    before = adapted[-1]
    r.server.client.rollback(r.robot_id, 0)
    back = r.stream([OBS_B] * settle)
    assert r.last.version == 0
    assert np.abs(back[0, MOTION] - before[MOTION]).max() <= DELTA + ROUNDING  # no jump across the rollback
    assert np.abs(np.diff(back[:, MOTION], axis=0)).max() <= DELTA + ROUNDING
    np.testing.assert_array_equal(back[-1], target)  # version 0's action again, reached in steps


def test_the_option_values() -> None:
    """One value limits the motion channels only; a list gives every channel its own (a gripper's included), inf
    none; anything else is refused, and so is a list of another length than a model's act_dim."""
    assert parse_max_action_delta(None) is None and parse_max_action_delta("") is None
    assert parse_max_action_delta("0.1") == (0.1,)
    assert parse_max_action_delta("0.1, 0.2,inf") == (0.1, 0.2, np.inf)
    for bad in ("fast", "0", "-0.1", "nan", "0.1,,0.2"):
        with pytest.raises(ValueError):
            parse_max_action_delta(bad)
    spec = {
        "act_dim": 3,
        "channels": {"motion": [0, 1], "gripper": [2]},
        "act_bounds": {"low": [-1] * 3, "high": [1] * 3},
    }
    one = RateLimit((0.1,))
    assert one.channel_deltas(spec).tolist() == [0.1, 0.1, np.inf]
    action, limited = one.limit("m", spec, np.float32([0.5, -0.5, -1.0]), np.float32([0.0, 0.0, 1.0]))
    assert limited and np.allclose(action, [0.1, -0.1, -1.0])
    listed = RateLimit((0.1, np.inf, 0.5))
    action, limited = listed.limit("m", spec, np.float32([0.5, -0.5, -1.0]), np.float32([0.95, 0.0, 1.0]))
    assert limited and np.allclose(action, [0.85, -0.5, 0.5])  # the gripper ramps too, as the list asks
    action, limited = one.limit("m", spec, np.float32([0.05, 0.0, 0.3]), np.float32([0.0, 0.0, 1.0]))
    assert not limited and action.tolist() == np.float32([0.05, 0.0, 0.3]).tolist()
    listed.check({"m": spec})
    with pytest.raises(ValueError, match="model 'other' has 2 action channels"):
        RateLimit((0.1, 0.2, 0.3)).check({"other": {**spec, "act_dim": 2}})


def test_the_server_refuses_a_bad_limit(bundle, tmp_path) -> None:
    base = ["--bundle", bundle, "--state-dir", str(tmp_path / "s"), "--insecure"]
    with pytest.raises(SystemExit, match="--max-action-delta: 2 values given; model 'grip' has 3 action channels"):
        server_main([*base, "--max-action-delta", "0.1,0.2"])
    with pytest.raises(SystemExit, match="every delta must be a number above 0"):
        server_main([*base, "--max-action-delta", "-1"])


def test_a_stop_is_not_overwritten_by_an_act_reply_computed_before_it(bundle, raw, tmp_path) -> None:
    """The race of a stop with an act in flight, in its one bad order: the reply's action is computed, the operator's
    stop completes, then the reply is served. The reply must be the hold action (stopped), and the robot's reference
    must stay the hold, so that on resume --max-action-delta ramps from rest. Real objects of the server, in this
    process: a Zenoh session on loopback, the registry of the bundle, the rate limit."""
    import asyncio

    import zenoh

    from dmil_deploy.protocol import zenoh_config
    from server.metrics import Metrics
    from server.registry import Registry
    from server.service import RobotService
    from server.zenoh_io import ZenohServer

    registry = Registry({"grip": load_bundle(bundle)}, tmp_path / "state")
    session = zenoh.open(zenoh_config("peer"))
    try:
        zs = ZenohServer(session, registry, Metrics(), "race-test", rate_limit=RateLimit((DELTA,)))
        service = RobotService(registry, zs, None, Metrics(), "numpy")
        robot, _ = registry.register("racer", "grip")
        spec = registry.models["grip"].spec
        served, stopped = zs._served(robot, spec, raw(OBS_A), OBS_A)  # the robot is moving
        assert not stopped and np.abs(served[MOTION]).max() > 0
        in_flight = raw(OBS_B)  # an act reply computed while the robot was still serving ...
        asyncio.run(service.set_stopped("racer", True))  # ... and the operator's stop lands before it is sent
        hold = robot.last_action.copy()
        assert (hold[MOTION] == 0).all() and hold[GRIPPER] == served[GRIPPER]
        action, stopped = zs._served(robot, spec, in_flight, OBS_B)
        assert stopped and np.array_equal(action, hold)  # the hold is sent, not the stale reply
        assert np.array_equal(robot.last_action, hold)  # and the reference stays at rest
        asyncio.run(service.set_stopped("racer", False))
        resumed, _ = zs._served(robot, spec, raw(OBS_B), OBS_B)
        assert np.abs(resumed[MOTION]).max() <= DELTA + ROUNDING  # resumed from rest
        zs.close()
    finally:
        session.close()
