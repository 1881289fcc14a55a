"""The observation limits refuse poison, not ordinary demonstrations: the shipped bundles' limits follow the rule
(training range +- 10 stds, at least a slot kind's least margin, never past its physical range), and an ordinary
expert demonstration of a held-out task that the old limits refused is admitted.

The refusal rates of every shipped bundle over 30 expert demonstrations of each of its tasks are measured by
experiments/obs-limits/refusals.py (docs/bundle.md); the poisonings stay refused (tests/test_demo_poisoning.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dmil_deploy.deploy.adaptation import check_obs_range
from dmil_deploy.deploy.bundle import load_bundle, obs_limits_of
from dmil_deploy.embodiments import EMBODIMENTS, parse_key

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted(p for p in (ROOT / "bundles").iterdir() if (p / "spec.json").is_file())


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_the_shipped_bundles_limits_are_this_versions_rule(path: Path) -> None:
    """`dmil export BUNDLE` recomputes the limits; the shipped bundles were re-exported with their weights kept."""
    bundle = load_bundle(path)
    emb = EMBODIMENTS[parse_key(bundle.spec["embodiment"])[0]]
    recorded = bundle.spec["obs_limits"]
    again = obs_limits_of(bundle.spec["obs_bounds"], bundle.normalizer, recorded["margin_std"], emb)
    assert again == recorded
    assert bundle.spec["obs_kinds"] == dict(emb.obs_kinds)
    low, high = bundle.limits.obs_low, bundle.limits.obs_high
    least, physical_low, physical_high = emb.slot_kinds()
    bounds_low, bounds_high = (np.asarray(bundle.spec["obs_bounds"][k], np.float32) for k in ("low", "high"))
    assert (low <= bounds_low).all() and (high >= bounds_high).all()
    kinded = least > 0  # at least the least margin, unless the value cannot physically go further
    reach_low = np.maximum(bounds_low - least, np.minimum(physical_low, bounds_low)).astype(np.float32)
    reach_high = np.minimum(bounds_high + least, np.maximum(physical_high, bounds_high)).astype(np.float32)
    assert (low[kinded] <= reach_low[kinded] + 1e-7).all() and (high[kinded] >= reach_high[kinded] - 1e-7).all()


@pytest.mark.sim
def test_an_ordinary_lift_demonstration_the_old_limits_refused_is_admitted() -> None:
    """Few-shot seed block 40 of Lift (held out of the Panda bundle): the expert turns the cube a little more than
    the training cubes were (object_b_quat[0] = -0.028, the old limits stopped at -0.0239)."""
    pytest.importorskip("robosuite")
    from dmil_deploy.envs.registry import simulator
    from dmil_deploy.envs.rollout import fewshot_demos

    bundle = load_bundle(ROOT / "bundles" / "panda")
    adapter = simulator("robosuite").make_adapter("Lift")
    try:
        demo = fewshot_demos(adapter, 1, block=40)[0]
    finally:
        adapter.close()
    channel = bundle.obs_names.index("object_b_quat[0]")
    assert demo.observations[:, channel].min() < -0.0239  # what made the old limits refuse it
    check_obs_range(bundle, demo.observations, "Lift, few-shot block 40")  # raises out_of_range if refused
