"""Demonstration generation (deploy/generate.py): the demonstration comes back unchanged at its own positions, the
generated one starts at the target and its actions drive its own hand path, previous-frame and difference slots
stay consistent, robots without frames are refused, and a generated Meta-world demonstration succeeds open loop."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dmil_deploy.deploy.generate import (
    GenerationUnavailable,
    Target,
    generate,
    generate_many,
    layout_from_spec,
    layout_of,
    phases_of,
    sample_targets,
    target_of,
)
from dmil_deploy.embodiments import (
    FRANKA_KITCHEN,
    PANDA_ROBOSUITE,
    POINT_MASS,
    SAWYER_METAWORLD,
    EmbodimentFileError,
    embodiment_from_dict,
    generic,
)

ROOT = Path(__file__).resolve().parents[1]
SAWYER = layout_of(SAWYER_METAWORLD)
HAND, OBJ, GOAL, PREV_HAND, PREV_OBJ = slice(0, 3), slice(4, 7), slice(36, 39), slice(18, 21), slice(22, 25)


def path(points: list, steps: list[int]) -> np.ndarray:
    """A piecewise-linear path through `points`, `steps[i]` steps per leg."""
    legs = [np.linspace(a, b, n, endpoint=False) for a, b, n in zip(points[:-1], points[1:], steps, strict=True)]
    return np.vstack([*legs, points[-1][None]])


def pick_place_demo(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A Sawyer pick-and-place in Meta-world's layout, made up: the hand travels above the puck, descends, waits
    for the grip, carries the puck to the goal; the previous-frame slots hold the step before; the actions are the
    path's change x 100 plus a residual (the mocap's lag)."""
    rng = np.random.default_rng(seed)
    start, puck, goal = np.array([0.0, 0.6, 0.2]), np.array([0.05, 0.7, 0.02]), np.array([-0.1, 0.8, 0.2])
    hand = path([start, puck + np.array([0, 0, 0.1]), puck, puck, goal, goal], [20, 12, 6, 25, 8])
    steps = len(hand)
    carry = 38  # the puck leaves its place with the hand from here
    obj = np.tile(puck, (steps, 1))
    obj[carry:] = puck + hand[carry:] - hand[carry]
    obs = np.zeros((steps, 39))
    obs[:, HAND], obs[:, 3], obs[:, OBJ], obs[:, 7] = hand, 1.0, obj, 1.0
    obs[:, GOAL] = goal
    obs[:, 18:36] = np.vstack([obs[:1, :18], obs[:-1, :18]])
    actions = np.zeros((steps, 4))
    actions[:-1, :3] = 100 * np.diff(hand, axis=0) + rng.normal(0, 0.05, (steps - 1, 3))
    actions[:, 3] = np.where(np.arange(steps) >= carry - 4, 1.0, -1.0)
    return obs.astype(np.float32), actions.astype(np.float32)


def test_the_demonstration_at_its_own_positions_comes_back_exactly() -> None:
    obs, actions = pick_place_demo()
    for layout in (SAWYER, replace(SAWYER, act_low=-np.ones(4), act_high=np.ones(4))):
        new_obs, new_actions, info = generate(obs, actions, target_of(obs[0], layout), layout)
        assert np.array_equal(new_obs, obs) and np.array_equal(new_actions, actions) and info["clipped_steps"] == 0
        assert new_obs.dtype == obs.dtype and new_actions.dtype == actions.dtype


def test_the_generated_demonstration_starts_at_the_target_and_its_actions_drive_its_hand() -> None:
    obs, actions = pick_place_demo()
    target = Target({"object:1": np.array([-0.05, 0.65, 0.02]), "goal": np.array([0.1, 0.85, 0.15])})
    new_obs, new_actions, info = generate(obs, actions, target, SAWYER)
    for where in (OBJ, PREV_OBJ):
        assert np.allclose(new_obs[0, where], target.positions["object:1"])
    assert np.allclose(new_obs[0, GOAL], target.positions["goal"]) and np.allclose(new_obs[0, HAND], obs[0, HAND])
    assert np.allclose(new_obs[:, GOAL], target.positions["goal"])  # the goal is where the target puts it throughout
    # the hand's per-step change is the action's xyz / scale less the demonstration's own residual
    residual = actions[:-1, :3] - 100 * np.diff(obs[:, HAND], axis=0)
    assert np.allclose(np.diff(new_obs[:, HAND], axis=0), (new_actions[:-1, :3] - residual) / 100, atol=1e-6)
    assert np.array_equal(new_actions[:, 3], actions[:, 3])  # the gripper is carried over
    # previous-frame slots are a step behind; the puck rests at its new place, then moves with the hand
    assert np.allclose(new_obs[1:, PREV_HAND], new_obs[:-1, HAND], atol=1e-6)
    assert np.allclose(new_obs[1:, PREV_OBJ], new_obs[:-1, OBJ], atol=1e-6)
    phases = info["phases"]
    assert phases.moved == 1 and phases.end == "goal" and 0 < phases.arrive < phases.contact < phases.settle
    assert np.allclose(new_obs[: phases.contact, OBJ], target.positions["object:1"], atol=1e-6)
    grip = new_obs[phases.contact :, HAND] - new_obs[phases.contact :, OBJ]
    assert np.allclose(grip, obs[phases.contact :, HAND] - obs[phases.contact :, OBJ], atol=1e-6)
    # tied to the puck while the hand works at it, to the goal at the end
    at_puck = new_obs[phases.arrive : phases.contact, HAND] - obs[phases.arrive : phases.contact, HAND]
    assert np.allclose(at_puck, target.positions["object:1"] - obs[0, OBJ], atol=1e-6)
    assert np.allclose(new_obs[-1, HAND] - obs[-1, HAND], target.positions["goal"] - obs[0, GOAL], atol=1e-6)


def test_actions_stay_within_the_limits_and_the_path_follows_what_they_do() -> None:
    obs, actions = pick_place_demo()
    layout = replace(SAWYER, act_low=-np.ones(4), act_high=np.ones(4))
    target = Target({"object:1": obs[0, OBJ] + [0.2, -0.2, 0], "goal": obs[0, GOAL] + [0.2, 0.1, 0]})
    new_obs, new_actions, info = generate(obs, actions, target, layout)
    assert info["clipped_steps"] > 0 and np.abs(new_actions).max() <= 1.0 + 1e-6
    residual = actions[:-1, :3] - 100 * np.diff(obs[:, HAND], axis=0)
    assert np.allclose(np.diff(new_obs[:, HAND], axis=0), (new_actions[:-1, :3] - residual) / 100, atol=1e-5)


def test_a_panda_difference_slot_and_its_previous_action_stay_consistent() -> None:
    emb, rng = PANDA_ROBOSUITE, np.random.default_rng(1)
    s = emb.slices
    obs, actions = np.zeros((40, emb.obs_dim)), rng.uniform(-0.5, 0.5, (40, 7))
    eef = np.cumsum(actions[:, :3] / 20, axis=0)
    obs[:, s["robot0_eef_pos"]], obs[:, s["object_a_pos"]] = eef, [0.1, 0.0, 0.8]
    obs[:, s["object_b_pos"]] = [0.0, 0.1, 0.8]
    obs[:, s["object_a_to_eef_pos"]] = eef - obs[:, s["object_a_pos"]]
    obs[:, s["object_b_to_eef_pos"]] = eef - obs[:, s["object_b_pos"]]
    obs[1:, s["prev_action"]] = actions[:-1]
    target = Target({"object:1": np.array([0.15, -0.05, 0.8]), "object:2": np.array([-0.05, 0.12, 0.8])})
    new_obs, new_actions, _ = generate(obs, actions, target, layout_of(emb))
    for n in "ab":
        rel = new_obs[:, s["robot0_eef_pos"]] - new_obs[:, s[f"object_{n}_pos"]]
        assert np.allclose(new_obs[:, s[f"object_{n}_to_eef_pos"]], rel)
    assert np.allclose(new_obs[1:, s["prev_action"]], new_actions[:-1]) and not np.allclose(new_actions, actions)
    assert np.array_equal(new_actions[:, 3:], actions[:, 3:])  # rotation and gripper channels are carried over


@pytest.mark.parametrize("emb", [FRANKA_KITCHEN, POINT_MASS, generic(5, 2)], ids=lambda e: e.name)
def test_an_embodiment_without_frames_is_refused(emb) -> None:
    with pytest.raises(GenerationUnavailable, match=r"does not declare the hand's slot and an action model"):
        layout_of(emb)
    spec = json.loads((ROOT / "bundles" / "kitchen" / "spec.json").read_text())
    with pytest.raises(GenerationUnavailable, match="franka-kitchen"):
        layout_from_spec(spec)


def test_a_bundle_spec_gives_the_embodiments_layout() -> None:
    spec = json.loads((ROOT / "bundles" / "metaworld-ml45" / "spec.json").read_text())
    layout = layout_from_spec(spec)
    assert np.array_equal(layout.hand, SAWYER.hand) and layout.scale == 100.0 and layout.hand_channels == (0, 1, 2)
    assert {k: v.tolist() for k, v in layout.positions.items()} == {k: v.tolist() for k, v in SAWYER.positions.items()}
    assert layout.act_high.tolist() == [1.0] * 4 and len(layout.slots) == len(SAWYER.slots) == 7


def test_targets_are_sampled_from_a_seed_within_the_training_range() -> None:
    obs, actions = pick_place_demo()
    spec = json.loads((ROOT / "bundles" / "metaworld-ml45" / "spec.json").read_text())
    low, high = np.array(spec["obs_bounds"]["low"]), np.array(spec["obs_bounds"]["high"])
    targets = sample_targets(obs[0], SAWYER, low, high, 6, seed=3)
    again = sample_targets(obs[0], SAWYER, low, high, 6, seed=3)
    for a, b in zip(targets, again, strict=True):
        assert all(np.array_equal(a.positions[k], b.positions[k]) for k in a.positions)
    assert set(targets[0].positions) == {"object:1", "goal"}  # obj2 is absent (all zero) in this demonstration
    for t in targets:
        assert t.positions["object:1"][2] == pytest.approx(obs[0, 6])  # the puck stays on the table
        for key, dims in SAWYER.positions.items():
            if key in t.positions:
                assert np.all(t.positions[key] >= low[dims]) and np.all(t.positions[key] <= high[dims])
    tied = sample_targets(obs[0], SAWYER, low, high, 3, seed=3, goal_with_object=True)
    for t in tied:
        assert np.allclose(t.positions["goal"] - obs[0, GOAL], t.positions["object:1"] - obs[0, OBJ], atol=1e-6)
    made, record = generate_many(obs, actions, targets, SAWYER)
    assert len(made) == record.generated == 6 and record.moved_object == 1 and record.end_frame == "goal"
    assert list(record.phases) == ["transit", "approach", "carry", "end"] and record.source_steps == len(obs)
    assert json.loads(json.dumps(record.to_dict()))["phases"] == record.phases


def test_a_demonstration_whose_object_never_moves_ends_at_the_frame_the_hand_ends_nearest() -> None:
    obs, _ = pick_place_demo()
    obs[:, OBJ], obs[:, PREV_OBJ] = obs[0, OBJ], obs[0, OBJ]  # a reach: the hand goes to the goal, the puck stays
    phases = phases_of(obs, SAWYER)
    assert phases.moved is None and phases.end == "goal" and phases.arrive < phases.steps


@pytest.mark.parametrize(
    ("slot", "extra", "message"),
    [
        ("hand_pos", {"frame": "elbow"}, "frame 'elbow': give 'hand'"),
        ("gripper_distance", {"previous": True}, "'previous' needs the slot's 'frame'"),
        ("gripper_distance", {"frame": "goal"}, "of frame 'goal' must have 3 values"),
        ("prev_hand_pos", {"frame": "hand"}, "are both the current 'hand'"),
        ("goal_pos", {"frame": "action", "previous": True}, "must have 4 values"),
    ],
)
def test_wrong_frames_are_refused_naming_the_slot(slot, extra, message) -> None:
    data = SAWYER_METAWORLD.to_file_dict()
    for entry in data["observation"]:
        if entry["key"] == slot:
            entry.pop("previous", None)
            entry |= extra
    with pytest.raises(EmbodimentFileError, match=message):
        embodiment_from_dict(data)


def test_a_wrong_action_model_is_refused_and_a_right_one_round_trips(tmp_path) -> None:
    data = SAWYER_METAWORLD.to_file_dict()
    wrong = (
        ({"hand_displacement": [0, 1, 3], "scale": 100}, "names a gripper channel"),
        ({"hand_displacement": [0, 1, 2], "scale": 0}, "'action_model.scale' must be"),
        ({"hand_displacement": [0, 1, 9], "scale": 1}, r"distinct channels in \[0, 3\]"),
    )
    for model, message in wrong:
        with pytest.raises(EmbodimentFileError, match=message):
            embodiment_from_dict(data | {"action_model": model})
    emb = embodiment_from_dict(data | {"action_model": {"hand_displacement": [0, 1, 2], "scale": 50}})
    assert emb != SAWYER_METAWORLD and emb.action_model.scale == 50.0 and emb.generates
    assert embodiment_from_dict(json.loads(json.dumps(emb.to_file_dict()))) == emb


SIM_PAIR = (1_200_000, 1_200_001)  # few-shot seed block 200 (generator_check.py's): a pair where it succeeds


@pytest.mark.sim
def test_a_generated_reach_demonstration_succeeds_open_loop_from_the_targets_initial_state() -> None:
    from dmil_deploy.envs.metaworld.adapter import MetaworldAdapter
    from dmil_deploy.envs.rollout import ExpertPolicy, run_episode

    adapter = MetaworldAdapter("reach-v3")
    layout = replace(SAWYER, act_low=adapter.act_low, act_high=adapter.act_high)
    source, target = (run_episode(adapter, ExpertPolicy(adapter), s, trim=10) for s in SIM_PAIR)  # noise-free
    assert source.success and target.success
    obs, actions = np.array(source.observations), np.array(source.actions)
    _, new_actions, _ = generate(obs, actions, target_of(np.array(target.observations), layout), layout)

    def replay(acts) -> bool:
        adapter.reset(SIM_PAIR[1])
        return any(adapter.step(a)[1] for a in acts)

    try:
        assert replay(new_actions) and not replay(actions)  # the untransformed demonstration misses the new goal
    finally:
        adapter.close()


def test_an_object_is_read_where_it_first_rests() -> None:
    obs, actions = pick_place_demo()
    stale = obs.copy()
    stale[0, OBJ] = obs[0, OBJ] + [0.03, -0.04, 0.0]  # Meta-world's first observation of dial-turn: elsewhere
    assert np.allclose(target_of(stale, SAWYER).positions["object:1"], obs[1, OBJ])
    assert phases_of(stale, SAWYER) == phases_of(obs, SAWYER)
    new_obs, new_actions, _ = generate(stale, actions, target_of(stale, SAWYER), SAWYER)
    assert np.array_equal(new_obs, stale) and np.array_equal(new_actions, actions)


def test_adaptation_adds_the_generated_demonstrations_and_reports_them(tmp_path) -> None:
    """`generate` in the adaptation settings: the batch holds the posted demonstration and N generated from it (the
    shipped ML45 bundle, a made-up pick-and-place); the report says what was made; a robot without frames is refused
    before any work."""
    from dmil_deploy.algo.config import make_config
    from dmil_deploy.data.demos import Demo
    from dmil_deploy.deploy.adaptation import adapt
    from dmil_deploy.deploy.bundle import initialised_bundle, load_bundle
    from dmil_deploy.settings import AdaptSettings, InputError

    bundle = load_bundle(ROOT / "bundles" / "metaworld-ml45")
    obs, actions = pick_place_demo()
    demo = Demo(obs, np.clip(actions, bundle.act_low, bundle.act_high), {})
    plain = adapt(bundle, [demo], AdaptSettings(steps=2, seed=3), backend="numpy")
    more = adapt(bundle, [demo], AdaptSettings(steps=2, seed=3, generate=3), backend="numpy")
    assert plain.report.generated == [] and (more.report.demos, more.report.demo_steps) == (1, len(obs))
    (record,) = more.report.generated
    assert record["generated"] == 3 and record["moved_object"] == 1 and record["mean_displacement_m"] > 0
    assert more.report.demo_digest == plain.report.demo_digest  # the digest is of what was posted
    assert more.report.low_loss_before != plain.report.low_loss_before  # the batch is not the same
    again = adapt(bundle, [demo], AdaptSettings(steps=2, seed=3, generate=3), backend="numpy")
    assert again.report.low_loss_after == more.report.low_loss_after  # the targets come from the seed
    with pytest.raises(InputError, match="generate must be an integer in"):
        AdaptSettings(generate=33).check()
    frameless = load_bundle(initialised_bundle(tmp_path / "b", make_config("synthetic", hidden=8, depth=1),
                                               generic(3, 2), obs_bound=1.0))  # fmt: skip
    flat = Demo(np.zeros((10, 3), np.float32), np.zeros((10, 2), np.float32), {})
    with pytest.raises(InputError) as refused:
        adapt(frameless, [flat], AdaptSettings(steps=1, generate=2), backend="numpy")
    assert refused.value.code == "generation_unavailable"


def test_meta_training_inner_batches_draw_from_demonstrations_generated_from_theirs(tmp_path) -> None:
    """--inner-generate: tau1 and tau2 draw windows from the inner demonstration and those generated from it (which
    start at other positions); tau3 and tau4 only from the task's other demonstrations; a resumed run draws the same."""
    from dmil_deploy.algo.config import make_config
    from dmil_deploy.data.demos import Demo
    from dmil_deploy.train.trainer import Trainer

    demos = {"pick": [Demo(*pick_place_demo(seed)) for seed in range(3)]}
    extra = {"embodiment": SAWYER_METAWORLD.key, "embodiment_definition": SAWYER_METAWORLD.to_file_dict()}
    cfg = make_config("synthetic", steps=2, window=20, tasks_per_step=1, trajs_per_batch=16, inner_demos=1,
                      inner_generate=4, checkpoint_every=1)  # fmt: skip
    trainer = Trainer(cfg, demos, out_dir=tmp_path / "run", extra=extra, progress=False)
    norm = trainer.norm
    (batches,) = trainer.sampler.meta_batch(1, 16, 20, inner_demos=1)
    real = np.concatenate([norm.norm_obs(d.observations) for d in demos["pick"]])

    def unseen(batch) -> int:  # windows with a state no real demonstration has
        rows = batch.obs.reshape(-1, batch.obs.shape[-1]).numpy()[batch.mask.reshape(-1).numpy() > 0]
        return sum(not np.isclose(real, row, atol=1e-5).all(1).any() for row in rows)

    assert unseen(batches.tau1) > 0 and unseen(batches.tau2) > 0  # generated windows in the inner batches
    assert unseen(batches.tau3) == 0 and unseen(batches.tau4) == 0  # the outer ones are real demonstrations
    straight = Trainer(cfg, demos, out_dir=tmp_path / "straight", extra=extra, progress=False).train().state_dict()
    Trainer(cfg, demos, out_dir=tmp_path / "stopped", extra=extra, progress=False).train(steps=1)
    resumed = Trainer(cfg, demos, out_dir=tmp_path / "stopped", extra=extra, progress=False).train().state_dict()
    assert all(np.array_equal(resumed[k].numpy(), straight[k].numpy()) for k in straight)
    with pytest.raises(ValueError, match="needs inner_demos"):
        make_config("synthetic", inner_generate=4)
    bare = {"embodiment": POINT_MASS.key, "embodiment_definition": POINT_MASS.to_file_dict()}
    points = {"a": [Demo(np.zeros((5, 2)), np.zeros((5, 2))) for _ in range(3)]}
    with pytest.raises(ValueError, match="--inner-generate: embodiment point-mass"):
        Trainer(make_config("synthetic", inner_demos=1, inner_generate=2), points, extra=bare, progress=False)
