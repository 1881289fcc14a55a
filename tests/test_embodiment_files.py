"""Embodiments are files: the built-in robots' files, a user's file read by training, export, re-export and the
server's bundle check, and the errors a wrong file gets."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dmil_deploy.algo.config import make_config
from dmil_deploy.data.demos import Normalizer
from dmil_deploy.deploy.adaptation import check_obs_range
from dmil_deploy.deploy.bundle import BundleError, initialised_bundle, load_bundle, reexport_bundle
from dmil_deploy.embodiments import (
    BUILTIN,
    EMBODIMENTS,
    EmbodimentFileError,
    embodiment_from_dict,
    load_embodiment,
    parse_key,
    register,
    resolve_embodiment,
)
from dmil_deploy.settings import InputError

ROOT = Path(__file__).resolve().parents[1]
ARM = {
    "format": "dmil-embodiment/1",
    "name": "test-two-link-arm",
    "version": 2,
    "about": "a made-up arm of this test",
    "observation": [
        {"key": "joint_pos", "dim": 2, "least_std": 0.05},
        {"key": "cube_quat", "dim": 4, "kind": "quaternion"},
        {"key": "cube_pos", "dim": 3},
    ],
    "actions": ["dq1", "dq2", "grip"],
    "gripper_channels": [2],
    "hold_action": [0, 0, -1],
}


def arm_file(tmp_path: Path, **changes) -> Path:
    path = tmp_path / "arm.json"
    path.write_text(json.dumps({**ARM, **changes}))
    return path


def test_builtin_embodiments_are_files_that_round_trip_and_match_the_shipped_bundles(tmp_path) -> None:
    files = sorted(p.stem for p in BUILTIN.glob("*.json"))
    assert len(files) == 4 and set(files) <= set(EMBODIMENTS)
    for name in files:
        emb = EMBODIMENTS[name]
        assert load_embodiment(emb.to_file(tmp_path / f"{name}.json")) == emb
        assert set(emb.motion_channels) | set(emb.gripper_channels) == set(range(len(emb.act_names)))
    for bundle in ("metaworld-ml45", "panda", "kitchen"):
        spec = json.loads((ROOT / "bundles" / bundle / "spec.json").read_text())
        emb = resolve_embodiment(spec["embodiment"])
        ours = json.loads(json.dumps(emb.to_spec()))
        assert parse_key(spec.pop("embodiment")) == parse_key(ours.pop("embodiment"))  # "sawyer-metaworld" is /1
        assert {k: spec[k] for k in ours} == ours, bundle


def test_a_user_file_gives_slots_kinds_floors_and_channels(tmp_path) -> None:
    emb = resolve_embodiment(str(arm_file(tmp_path)))
    assert emb.key == "test-two-link-arm/2" and emb.obs_dim == 9
    assert emb.motion_channels == (0, 1) and emb.gripper_channels == (2,) and emb.hold_action == (0.0, 0.0, -1.0)
    assert emb.min_obs_std().tolist() == [0.05, 0.05] + [1e-3] * 7
    assert emb.slot_of() == ["joint_pos"] * 2 + ["cube_quat"] * 4 + ["cube_pos"] * 3
    assert resolve_embodiment("arm.json", base=tmp_path) == emb  # a manifest's path, relative to its data


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"format": "dmil-embodiment/0"}, "'format' must be"),
        ({"name": "My Arm"}, "'name' must be lower-case"),
        ({"version": 0}, "'version' must be a whole number"),
        ({"colour": "red"}, r"unknown field\(s\) \['colour'\]"),
        ({"observation": []}, "'observation' must be a non-empty list"),
        ({"observation": [{"key": "a", "dim": 2}, {"key": "a", "dim": 1}]}, "slot 'a' appears twice"),
        ({"observation": [{"key": "a", "dim": 0}]}, "slot 'a': 'dim' must be a whole number"),
        ({"observation": [{"key": "a", "dim": 1, "kind": "euler"}]}, "slot 'a': 'kind' must be one of"),
        ({"observation": [{"key": "a", "dim": 1, "least_std": 0}]}, "slot 'a': 'least_std' must be above 0"),
        ({"observation": [{"key": "a", "dim": 1, "least_margin": -1}]}, "'least_margin' must be at least 0"),
        ({"observation": [{"key": "a", "dim": 1, "unit": "m"}]}, r"slot 0: unknown field\(s\) \['unit'\]"),
        ({"actions": ["a", "a", "b"]}, "'actions' names a channel twice"),
        ({"gripper_channels": [3]}, r"'gripper_channels' must list action channel indices in \[0, 2\]"),
        ({"hold_action": [0, 0]}, "'hold_action' must be 3 finite numbers"),
        ({"hold_action": [0, 0, float("nan")]}, "'hold_action' must be 3 finite numbers"),
    ],
)
def test_a_wrong_file_is_refused_naming_the_field(tmp_path, changes, message) -> None:
    with pytest.raises(EmbodimentFileError, match=message) as err:
        load_embodiment(arm_file(tmp_path, **changes))
    assert str(tmp_path / "arm.json") in str(err.value)


def test_unreadable_files_and_unknown_names_say_what_to_do(tmp_path) -> None:
    with pytest.raises(EmbodimentFileError, match="no such embodiment file"):
        resolve_embodiment(str(tmp_path / "missing.json"))
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(EmbodimentFileError, match="not a readable JSON embodiment file"):
        load_embodiment(tmp_path / "bad.json")
    with pytest.raises(EmbodimentFileError, match=r"neither an embodiment file nor a known embodiment .*docs/embod"):
        resolve_embodiment("my-arm/1")
    with pytest.raises(EmbodimentFileError, match="this package's panda-robosuite is panda-robosuite/4"):
        resolve_embodiment("panda-robosuite/3")


def test_registering_a_builtin_name_with_another_definition_is_refused() -> None:
    changed = replace(EMBODIMENTS["sawyer-metaworld"], hold_action=(0.0, 0.0, 0.0, 1.0))
    with pytest.raises(EmbodimentFileError, match="'sawyer-metaworld' is a built-in embodiment"):
        register(changed)
    assert register(EMBODIMENTS["sawyer-metaworld"]) is EMBODIMENTS["sawyer-metaworld"]  # the same: a no-op


def narrow_bundle(tmp_path: Path, emb) -> Path:
    """A bundle whose training std is tiny everywhere: limits = obs_bounds (+-1) widened by 10 x 1e-3."""
    dim, act = emb.obs_dim, len(emb.act_names)
    norm = Normalizer(np.zeros(dim, np.float32), np.full(dim, 1e-3, np.float32), np.zeros(act, np.float32),
                      np.ones(act, np.float32))  # fmt: skip
    return initialised_bundle(tmp_path / "arm-bundle", make_config("cpu", hidden=8, depth=1), emb, norm, obs_bound=1.0)


def test_a_refusal_names_the_slot_and_a_least_margin_in_the_file_widens_it(tmp_path) -> None:
    emb = load_embodiment(arm_file(tmp_path))
    bundle = load_bundle(narrow_bundle(tmp_path, emb))
    obs = np.zeros((5, emb.obs_dim), np.float32)
    obs[3, 7] = 1.3  # cube_pos[1]: 0.3 past the training range, 300 training stds
    with pytest.raises(InputError, match="cube_pos") as err:
        check_obs_range(bundle, obs, "the demo")
    assert err.value.code == "out_of_range" and "least_margin" in err.value.detail
    assert "dmil export BUNDLE --embodiment FILE" in err.value.detail
    wider = dict(ARM, observation=[*ARM["observation"][:2], {"key": "cube_pos", "dim": 3, "least_margin": 0.5}])
    wide = reexport_bundle(bundle.path, tmp_path / "wider", emb=embodiment_from_dict(wider))
    widened = load_bundle(wide)
    check_obs_range(widened, obs, "the demo")  # accepted now
    assert widened.spec["obs_limits"]["least_margin"] == {"cube_pos": 0.5}
    assert np.array_equal(widened.limits.obs_high[:6], bundle.limits.obs_high[:6])  # the other slots as they were
    assert np.allclose(widened.limits.obs_high[6:], 1.5)
    for name in bundle.params.high:
        assert bool((widened.params.high[name] == bundle.params.high[name]).all())  # weights unchanged


def test_a_bundle_disagreeing_with_a_registered_file_is_refused(tmp_path) -> None:
    """What `dmil-server --embodiment FILE` does before it loads its bundles."""
    from server.cli import parse_bundles, register_embodiments

    emb = load_embodiment(arm_file(tmp_path, name="test-arm-registered"))
    path = narrow_bundle(tmp_path, emb)
    relabelled = dict(ARM, name="test-arm-registered", observation=[*reversed(ARM["observation"])])
    (tmp_path / "relabelled.json").write_text(json.dumps(relabelled))
    try:
        register_embodiments([str(arm_file(tmp_path, name="test-arm-registered"))])
        assert parse_bundles([str(path)])  # the bundle agrees with its file
        with pytest.raises(SystemExit, match="another definition; give yours a new name"):
            register_embodiments([str(tmp_path / "relabelled.json")])
        EMBODIMENTS.pop("test-arm-registered")
        register_embodiments([str(tmp_path / "relabelled.json")])
        with pytest.raises(SystemExit, match="obs_keys disagree with that version's from slot 0"):
            parse_bundles([str(path)])
    finally:
        EMBODIMENTS.pop("test-arm-registered", None)
    with pytest.raises(SystemExit, match=r"--embodiment: .*no such embodiment file"):
        register_embodiments([str(tmp_path / "none.json")])
    assert load_bundle(path).spec["embodiment"] == "test-arm-registered/2"  # unregistered: served unchecked


def test_reexport_with_another_robots_file_is_refused(tmp_path) -> None:
    path = narrow_bundle(tmp_path, load_embodiment(arm_file(tmp_path)))
    with pytest.raises(BundleError, match="not for sawyer-metaworld/1"):
        reexport_bundle(path, tmp_path / "out", emb=EMBODIMENTS["sawyer-metaworld"])
