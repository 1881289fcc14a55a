"""robosuite adapter: the shared observation layout, seeded placements, and the scripted experts' success."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("robosuite")

from dmil_deploy.envs.robosuite.adapter import OBS_DIM, TASKS, RobosuiteAdapter
from dmil_deploy.envs.rollout import ExpertPolicy, run_episode

# Seeds every expert solved when measured (seeds 0..49 all succeeded); the bound leaves one failure of slack.
EXPERT_SEEDS = (0, 1, 2, 3, 4)
MIN_SUCCESSES = 4


@pytest.fixture(scope="module", params=TASKS)
def adapter(request):
    ad = RobosuiteAdapter(request.param)
    yield ad
    ad.close()


def _rollout(ad: RobosuiteAdapter, seed: int) -> tuple[bool, int]:
    episode = run_episode(ad, ExpertPolicy(ad), seed)
    for act, obs in zip(episode.actions, episode.observations, strict=True):
        assert act.shape == (7,) and act.dtype == np.float32
        assert np.all(act >= -1.0) and np.all(act <= 1.0)
        assert obs.shape == (OBS_DIM,) and obs.dtype == np.float32
    return episode.success, episode.steps


def test_interface_and_layout(adapter):
    assert adapter.obs_dim == OBS_DIM == 66
    assert adapter.act_dim == 7
    assert adapter.control_rate_hz == 20.0
    assert adapter.act_low.dtype == adapter.act_high.dtype == np.float32
    np.testing.assert_array_equal(adapter.act_low, -np.ones(7, dtype=np.float32))
    np.testing.assert_array_equal(adapter.act_high, np.ones(7, dtype=np.float32))
    obs = adapter.reset(0)
    assert obs.shape == (66,) and obs.dtype == np.float32
    raw = adapter.env._get_observations(force_update=True)
    np.testing.assert_allclose(obs[:50], raw["robot0_proprio-state"], atol=1e-6)
    np.testing.assert_allclose(obs[35:38], raw["robot0_eef_pos"], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(obs[53:57]), 1.0, atol=1e-5)  # object A's quaternion
    task = adapter.task
    if task == "Lift":
        np.testing.assert_allclose(obs[50:53], raw["cube_pos"], atol=1e-6)
        assert not obs[57:66].any()
    elif task == "Stack":
        np.testing.assert_allclose(obs[50:53], raw["cubeA_pos"], atol=1e-6)
        np.testing.assert_allclose(obs[57:60], raw["cubeB_pos"], atol=1e-6)
    elif task == "PickPlaceCan":
        np.testing.assert_allclose(obs[50:53], raw["Can_pos"], atol=1e-6)
    elif task == "NutAssemblySquare":
        np.testing.assert_allclose(obs[50:53], raw["SquareNut_pos"], atol=1e-6)
    if task != "Door":
        assert not obs[64:66].any()
    if task != "Lift":
        np.testing.assert_allclose(np.linalg.norm(obs[60:64]), 1.0, atol=1e-5)  # object B's quaternion


def test_seeded_placements(adapter):
    first = adapter.reset(7)
    for _ in range(5):  # play a little between the resets
        adapter.step(adapter.expert_action(first))
    other = adapter.reset(8)
    again = adapter.reset(7)
    np.testing.assert_array_equal(first, again)
    # The Door's placement range is small (2 cm, 0.25 rad), so compare the whole object part of the observation.
    assert np.abs(first[50:64] - other[50:64]).max() > 1e-3


def test_expert_succeeds(adapter):
    results = [_rollout(adapter, seed) for seed in EXPERT_SEEDS]
    wins = sum(ok for ok, _ in results)
    assert wins >= MIN_SUCCESSES, f"{adapter.task}: expert solved {wins}/{len(EXPERT_SEEDS)} ({results})"


def test_step_past_the_limit_raises(adapter):
    adapter.reset(0)
    adapter.steps = adapter.max_steps  # as if the episode had run its course
    with pytest.raises(RuntimeError):
        adapter.step(np.zeros(7, dtype=np.float32))
    adapter.reset(0)
    assert adapter.steps == 0


def test_unknown_task():
    with pytest.raises(ValueError):
        RobosuiteAdapter("NoSuchTask")
