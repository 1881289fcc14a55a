"""Every finite observation, however wild, gets a finite action within the bounds: through a real dmil-server over
Zenoh with the shipped bundles, and from every backend of every shipped bundle."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from server_harness import act_err, act_ok
from serving import (
    KITCHEN,
    ML45,
    PANDA,
)  # fmt: skip

from dmil_deploy.client import open_session
from dmil_deploy.deploy.bundle import load_bundle
from dmil_deploy.deploy.hierarchy_policy import meta_trained_policy
from dmil_deploy.embodiments import PANDA_ROBOSUITE

pytestmark = [pytest.mark.server, pytest.mark.sim]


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
def test_acts_are_finite_and_in_bounds_for_every_finite_observation(mw_server, model, obs_dim, act_dim) -> None:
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
def test_property_every_backend_acts_finitely_on_random_finite_observations(path) -> None:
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
