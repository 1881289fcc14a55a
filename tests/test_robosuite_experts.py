"""robosuite adapter: the shared observation layout, seeded placements, and the scripted experts' success."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("robosuite")

from dmil_deploy.embodiments import PANDA_ROBOSUITE
from dmil_deploy.envs.geometry import quat_xyzw_to_mat
from dmil_deploy.envs.robosuite.adapter import OBS_DIM, TASKS, RobosuiteAdapter
from dmil_deploy.envs.rollout import ExpertPolicy, run_episode

pytestmark = pytest.mark.sim

# Seeds every expert solved when measured (of seeds 0..49 the Panda5 experts and Milk solved all, Bread 49,
# Cereal 48, the round nut 46, none failing on these five); the bound leaves one failure of slack.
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


# Each task's object A / B as robosuite's own observables name them (None: a fixed target or no object B).
OBJECT_OBSERVABLES = {
    "Lift": ("cube", None),
    "Stack": ("cubeA", "cubeB"),
    "PickPlaceCan": ("Can", None),
    "PickPlaceMilk": ("Milk", None),
    "PickPlaceBread": ("Bread", None),
    "PickPlaceCereal": ("Cereal", None),
    "Door": ("latch", "door"),  # the lever's body (robosuite observes the handle's site, not the body)
    "NutAssemblySquare": ("SquareNut", None),
    "NutAssemblyRound": ("RoundNut", None),
}


def _slots(obs: np.ndarray) -> dict[str, np.ndarray]:
    return {key: obs[s] for key, s in PANDA_ROBOSUITE.slices.items()}


def _check_slots(ad: RobosuiteAdapter, obs: np.ndarray, prev_action: np.ndarray) -> None:
    """Every slot of the embodiment's layout equals the simulator quantity it names, read through robosuite's own
    observables (not the adapter's code path)."""
    raw = ad.env._get_observations(force_update=True)
    if ad.task == "Door":
        raw["latch_pos"] = ad.sim.data.body_xpos[ad.env.object_body_ids["latch"]]
    got = _slots(obs)
    for key in ("robot0_joint_pos", "robot0_eef_pos", "robot0_gripper_qpos", "robot0_gripper_qvel"):
        np.testing.assert_allclose(got[key], raw[key], atol=1e-5, err_msg=key)
    rot = quat_xyzw_to_mat(raw["robot0_eef_quat_site"])
    np.testing.assert_allclose(got["robot0_eef_rot"].reshape(3, 3), rot, atol=1e-5)
    a, b = OBJECT_OBSERVABLES[ad.task]
    np.testing.assert_allclose(got["object_a_pos"], raw[f"{a}_pos"], atol=1e-5)
    if f"{a}_quat" in raw:
        np.testing.assert_allclose(got["object_a_quat"], raw[f"{a}_quat"], atol=1e-5)
    np.testing.assert_allclose(got["object_a_to_eef_pos"], raw["robot0_eef_pos"] - raw[f"{a}_pos"], atol=1e-5)
    if f"{a}_quat" in raw:  # the object's rotation in the grip site's frame
        rel = rot.T @ quat_xyzw_to_mat(raw[f"{a}_quat"])
        np.testing.assert_allclose(got["object_a_rot_in_eef"].reshape(3, 3), rel, atol=1e-5)
    if b is not None:
        np.testing.assert_allclose(got["object_b_pos"], raw[f"{b}_pos"], atol=1e-5)
        np.testing.assert_allclose(got["object_b_to_eef_pos"], raw["robot0_eef_pos"] - raw[f"{b}_pos"], atol=1e-5)
        if f"{b}_quat" in raw:
            rel = rot.T @ quat_xyzw_to_mat(raw[f"{b}_quat"])
            np.testing.assert_allclose(got["object_b_rot_in_eef"].reshape(3, 3), rel, atol=1e-5)
    elif ad.task.startswith("PickPlace"):  # B: the object's target quadrant, robosuite's own table of them
        target = ad.env.target_bin_placements[ad.env.object_to_id[a.lower()]]
        np.testing.assert_allclose(got["object_b_pos"], target, atol=1e-5)
        np.testing.assert_allclose(got["object_b_to_eef_pos"], raw["robot0_eef_pos"] - target, atol=1e-5)
        np.testing.assert_allclose(got["object_b_rot_in_eef"].reshape(3, 3), rot.T, atol=1e-5)  # B: unrotated
    elif ad.task.startswith("NutAssembly"):  # B: the nut's own peg (peg1 takes the square nut, peg2 the round)
        peg = ad.sim.model.body_name2id({"SquareNut": "peg1", "RoundNut": "peg2"}[a])
        np.testing.assert_allclose(got["object_b_pos"], ad.sim.data.body_xpos[peg], atol=1e-5)
        peg_rot = ad.sim.data.body_xmat[peg].reshape(3, 3)
        np.testing.assert_allclose(got["object_b_rot_in_eef"].reshape(3, 3), rot.T @ peg_rot, atol=1e-5)
    elif ad.task == "Lift":
        for key in ("pos", "quat", "to_eef_pos", "rot_in_eef"):  # no object B: object A's values repeated
            np.testing.assert_array_equal(got[f"object_b_{key}"], got[f"object_a_{key}"], err_msg=key)
    if ad.task == "Door":
        np.testing.assert_allclose(got["articulation"], [raw["hinge_qpos"], raw["handle_qpos"]], atol=1e-5)
    else:
        assert not got["articulation"].any()
    np.testing.assert_allclose(got["prev_action"], prev_action, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(got["object_a_quat"]), 1.0, atol=1e-5)


def test_interface_and_layout(adapter):
    assert adapter.obs_dim == OBS_DIM == PANDA_ROBOSUITE.obs_dim and PANDA_ROBOSUITE.key == "panda-robosuite/4"
    assert adapter.act_dim == 7
    assert adapter.control_rate_hz == 20.0
    assert adapter.act_low.dtype == adapter.act_high.dtype == np.float32
    np.testing.assert_array_equal(adapter.act_low, -np.ones(7, dtype=np.float32))
    np.testing.assert_array_equal(adapter.act_high, np.ones(7, dtype=np.float32))
    obs = adapter.reset(0)
    assert obs.shape == (OBS_DIM,) and obs.dtype == np.float32
    _check_slots(adapter, obs, np.array(PANDA_ROBOSUITE.hold_action))
    for _ in range(4):  # a few steps in: the fingers, the arm and (when touched) the objects have moved
        action = adapter.expert_action(obs)
        action[:3] = np.clip(action[:3] + 1.5, -1, 1)  # out of bounds on purpose: the previous action is clipped
        obs, _ = adapter.step(action)
    _check_slots(adapter, obs, np.clip(action, -1, 1))


def test_seeded_placements(adapter):
    first = adapter.reset(7)
    for _ in range(5):  # play a little between the resets
        adapter.step(adapter.expert_action(first))
    other = adapter.reset(8)
    again = adapter.reset(7)
    np.testing.assert_array_equal(first, again)
    # The Door's placement range is small (2 cm, 0.25 rad), so compare every object slot of the observation.
    objects = np.r_[tuple(PANDA_ROBOSUITE.slices[k] for k in PANDA_ROBOSUITE.slices if k.startswith("object_"))]
    assert np.abs(first[objects] - other[objects]).max() > 1e-3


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
