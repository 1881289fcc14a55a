"""Objects the policy learns to ignore (`--randomize-untouched`): the embodiment file's scene objects, which objects a
demonstration leaves at rest, what their readings are replaced with in each segment (a reading from a demonstration
that moves the object, or a draw from its declared range), and the trainer that fits its normaliser and limits on
what it shows and resumes exactly."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from dmil_deploy.algo.config import make_config
from dmil_deploy.data.demos import Demo, Normalizer, TaskSampler
from dmil_deploy.data.future import conditioned
from dmil_deploy.data.untouched import UntouchedObjects
from dmil_deploy.embodiments import FRANKA_KITCHEN, EmbodimentFileError, embodiment_from_dict
from dmil_deploy.train.trainer import Trainer

FILE = {
    "format": "dmil-embodiment/1",
    "name": "test-table",
    "observation": [
        {"key": "hand", "dim": 2},
        {"key": "objects", "dim": 3, "objects": [
            {"name": "drawer", "dims": [0], "low": [0.0], "high": [0.5]},
            {"name": "lid", "dims": [1, 2], "low": [-1.0, 0.0], "high": [0.0, 2.0]},
        ]},
    ],
    "actions": ["dx", "dy"],
    "hold_action": [0.0, 0.0],
}
TABLE = embodiment_from_dict(FILE)
DRAWER, LID = 0, 1


def demo_moving(drawer: bool, rng: np.random.Generator, steps: int = 40) -> Demo:
    """The hand sweeping; the drawer opening from 0 to 0.4 if `drawer`, else at rest; the lid always at rest."""
    t = np.linspace(0, 1, steps)[:, None]
    hand = np.hstack([t, 1 - t]) + rng.normal(0, 0.01, (steps, 2))
    drawer_reading = 0.4 * t if drawer else np.full((steps, 1), 0.1)
    lid = np.tile([-0.5, 1.0], (steps, 1))
    return Demo(np.hstack([hand, drawer_reading, lid]), rng.normal(0, 1, (steps, 2)))


def tasks_of(rng: np.random.Generator) -> dict[str, list[Demo]]:
    return {"open": [demo_moving(True, rng) for _ in range(3)], "sweep": [demo_moving(False, rng) for _ in range(3)]}


def test_the_file_declares_objects_and_reads_back_as_written() -> None:
    assert [(o.name, o.slot, o.dims) for o in TABLE.scene_objects] == [("drawer", "objects", (0,)),
                                                                        ("lid", "objects", (1, 2))]  # fmt: skip
    assert TABLE.object_dims(TABLE.scene_objects[LID]).tolist() == [3, 4]
    assert embodiment_from_dict(TABLE.to_file_dict()) == TABLE
    kettle = FRANKA_KITCHEN.scene_objects[-1]
    assert kettle.name == "kettle" and FRANKA_KITCHEN.object_dims(kettle).tolist() == list(range(32, 39))


@pytest.mark.parametrize(
    ("objects", "message"),
    [
        ([{"name": "a", "dims": [3], "low": [0], "high": [1]}], r"'dims' must list the slot's dimensions"),
        ([{"name": "a", "dims": [0, 1], "low": [0, 0], "high": [1, 1]},
          {"name": "b", "dims": [1], "low": [0], "high": [1]}], "a dimension belongs to one object only"),
        ([{"name": "a", "dims": [0], "low": [1], "high": [0]}], "each 'low' must be at most its 'high'"),
        ([{"name": "a", "dims": [0], "low": [0, 1], "high": [1]}], "'low' must be 1 finite numbers"),
        ([{"name": "a", "dims": [0], "low": [0], "high": [1], "limits": 2}], r"unknown field\(s\) \['limits'\]"),
        ([], "must be a non-empty list"),
    ],
)  # fmt: skip
def test_a_wrong_objects_list_is_refused_naming_what_is_wrong(objects, message) -> None:
    data = {**FILE, "observation": [FILE["observation"][0], {"key": "objects", "dim": 3, "objects": objects}]}
    with pytest.raises(EmbodimentFileError, match=message):
        embodiment_from_dict(data)


def test_untouched_objects_get_data_readings_or_range_draws_held_over_the_segment() -> None:
    rng = np.random.default_rng(0)
    tasks = tasks_of(rng)
    demos = [d for ds in tasks.values() for d in ds]
    objects = UntouchedObjects.fit(TABLE, demos)
    assert objects.describe() == {"drawer": "data", "lid": "declared range"}  # no demonstration lifts the lid
    assert objects.untouched(tasks["open"][0].observations).tolist() == [LID]
    assert objects.untouched(tasks["sweep"][0].observations).tolist() == [DRAWER, LID]

    sweep = tasks["sweep"][0].observations
    drawn = [objects.randomize(sweep, [DRAWER, LID], rng) for _ in range(200)]
    for out in drawn:
        np.testing.assert_array_equal(out[:, :2], sweep[:, :2])  # the hand as recorded
        assert np.ptp(out[:, 2:], axis=0).max() == 0  # one reading per segment: an object at rest
    drawers = np.array([out[0, 2] for out in drawn])
    pool = np.concatenate([d.observations[:, 2] for d in tasks["open"]])
    assert np.isin(drawers, pool).all() and len(np.unique(drawers)) > 20  # readings of the drawer where it moves
    lids = np.array([out[0, 3:] for out in drawn])
    assert (lids >= [-1.0, 0.0]).all() and (lids <= [0.0, 2.0]).all()
    assert lids.std(0).min() > 0.2  # spread over the declared range, not left at the recorded [-0.5, 1.0]


def test_the_sampler_randomises_only_untouched_objects_and_keeps_the_actions() -> None:
    rng = np.random.default_rng(1)
    tasks = tasks_of(rng)
    demos = [d for ds in tasks.values() for d in ds]
    norm = Normalizer.fit(demos)
    plain = TaskSampler(tasks, norm, seed=3)
    randomised = TaskSampler(tasks, norm, seed=3, untouched=UntouchedObjects.fit(TABLE, demos))
    a, b = plain.segments("open", 8, 20), randomised.segments("open", 8, 20)
    torch.testing.assert_close(b.act, a.act)  # the same windows of the same demonstrations
    torch.testing.assert_close(b.obs[..., :3], a.obs[..., :3])  # the hand and the drawer this task opens
    assert not torch.allclose(b.obs[..., 3:], a.obs[..., 3:])
    assert float(b.obs[..., 3:].std(dim=1).max()) < 1e-5  # held within each segment
    assert float(b.obs[:, 0, 3:].std(dim=0).min()) > 0.1  # and differing between segments


def test_the_trainer_fits_limits_on_what_it_shows_records_the_draws_and_resumes_exactly(tmp_path) -> None:
    tasks = tasks_of(np.random.default_rng(2))
    cfg = make_config("synthetic", steps=4, window=20, tasks_per_step=2, checkpoint_every=2, randomize_untouched=True)
    extra = {"embodiment": TABLE.key, "embodiment_definition": TABLE.to_file_dict()}
    straight = Trainer(cfg, tasks, out_dir=tmp_path / "straight", extra=extra, progress=False)
    straight.train()
    low, high = straight.obs_bounds
    assert low[3:] == [-1.0, 0.0] and high[3:] == [0.0, 2.0]  # the lid's declared range, never seen moving
    assert straight.extra["untouched_objects"] == {"drawer": "data", "lid": "declared range"}
    assert straight.norm.obs_std[3] > 0.2  # the normaliser sees the lid's draws, not the one reading recorded

    Trainer(cfg, tasks, out_dir=tmp_path / "stopped", extra=extra, progress=False).train(steps=2)
    Trainer(cfg, tasks, out_dir=tmp_path / "stopped", extra=extra, progress=False).train()
    ours, theirs = (load_file(str(tmp_path / run / "weights.safetensors")) for run in ("stopped", "straight"))
    assert all(torch.equal(ours[name], theirs[name]) for name in theirs)


def test_randomising_needs_an_embodiment_that_declares_its_objects(tmp_path) -> None:
    tasks = tasks_of(np.random.default_rng(3))
    cfg = make_config("synthetic", steps=1, window=20, tasks_per_step=2, randomize_untouched=True)
    with pytest.raises(ValueError, match="the data names no embodiment"):
        Trainer(cfg, tasks, out_dir=tmp_path / "a", extra={}, progress=False)
    bare = {**FILE, "observation": [{"key": "hand", "dim": 2}, {"key": "objects", "dim": 3}]}
    extra = {"embodiment": "test-table/1", "embodiment_definition": bare}
    with pytest.raises(ValueError, match="declares none"):
        Trainer(cfg, tasks, out_dir=tmp_path / "b", extra=extra, progress=False)


def test_with_a_future_state_the_held_reading_is_the_objects_future_reading_too(tmp_path) -> None:
    """`--randomize-untouched` with `--future-horizon`: the appended future state of an untouched object carries the
    same one reading; a moved object's future, and the hand's, are as recorded; the two train together."""
    tasks = tasks_of(np.random.default_rng(4))
    demos = [d for ds in tasks.values() for d in ds]
    condition = np.array([0, 2, 4])  # the hand's first dimension, the drawer, the lid's second
    objects = UntouchedObjects.fit(TABLE, demos).with_condition(condition, 5)
    sweep = conditioned(tasks["sweep"][:1], 3, condition)[0].observations
    out = objects.randomize(sweep, [DRAWER, LID], np.random.default_rng(0))
    np.testing.assert_array_equal(out[:, [5]], sweep[:, [5]])  # the hand's future as recorded
    np.testing.assert_array_equal(out[:, 6], out[:, 2])  # the drawer's future: its held reading
    np.testing.assert_array_equal(out[:, 7], out[:, 4])  # the lid's second dimension
    assert out[0, 2] != sweep[0, 2]

    cfg = make_config("synthetic", steps=2, window=20, tasks_per_step=2, randomize_untouched=True,
                      future_horizon=3, future_slots=["objects"])  # fmt: skip
    extra = {"embodiment": TABLE.key, "embodiment_definition": TABLE.to_file_dict()}
    trainer = Trainer(cfg, tasks, out_dir=tmp_path / "both", extra=extra, progress=False)
    trainer.train()
    assert trainer.norm.condition.tolist() == [2, 3, 4]
    still, opening = trainer.sampler.segments("sweep", 4, 20).obs, trainer.sampler.segments("open", 4, 20).obs
    assert still.shape[-1] == 8  # the condition, normalised as its dimensions are: an object at rest reads alike
    torch.testing.assert_close(still[..., 5:8], still[..., 2:5], rtol=0, atol=0)
    assert not torch.equal(opening[..., 5], opening[..., 2])  # the drawer it opens: its own future
    torch.testing.assert_close(opening[..., 6:8], opening[..., 3:5], rtol=0, atol=0)  # the lid, held
