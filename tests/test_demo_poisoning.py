"""Demonstrations that poisoned a robot before: values beyond the observation limits are refused naming the
dimension, an adaptation that blows up is refused, one that goes through installs a finite policy; the robot
that was serving keeps serving, and a restart serves every robot as it was. Real dmil-server, Zenoh, MuJoCo and
the shipped bundles; loopback only."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from server_harness import post
from serving import (
    ACROSS_RESTART,
    JSON,
    ML45,
    adapt_body,
    adaptations,
    assert_unchanged,
    snapshot,
)  # fmt: skip

from dmil_deploy.client import open_session
from dmil_deploy.deploy.adaptation import adapt
from dmil_deploy.deploy.bundle import load_bundle
from dmil_deploy.embodiments import PANDA_ROBOSUITE
from dmil_deploy.settings import AdaptSettings, InputError

pytestmark = [pytest.mark.server, pytest.mark.sim]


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


@pytest.mark.outcome
def test_unusual_demos_are_refused_or_adapt_finitely_and_nothing_bad_is_installed(mw_server, mw_demo) -> None:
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


def test_spec_replies_carry_the_observation_range_and_limits(mw_server) -> None:
    mw_server.client.register("arm-spec-a", model="panda")
    session = open_session([mw_server.zenoh_endpoint])
    from dmil_deploy.client import ActClient

    spec = ActClient(session, "arm-spec-a", spec_timeout=2, unsigned=True).spec
    session.close()
    for s in (spec, mw_server.client.spec("arm-spec-a")):
        low, high = np.array(s["obs_limits"]["low"]), np.array(s["obs_limits"]["high"])
        assert len(low) == s["obs_dim"] == PANDA_ROBOSUITE.obs_dim and (low <= np.array(s["obs_bounds"]["low"])).all()
        assert (high >= np.array(s["obs_bounds"]["high"])).all()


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
