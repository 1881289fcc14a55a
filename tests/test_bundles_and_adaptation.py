"""Bundles (export, load, refusals) and the adaptation runtime (validation, determinism, backends, saving)."""

import json
import pickle
import re
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from safetensors.torch import load_file, save_file
from server_harness import ServerProcess

from dmil_deploy.algo.config import make_config
from dmil_deploy.algo.dmil import hierarchy_actions
from dmil_deploy.data.demos import Demo, demos_to_batch
from dmil_deploy.deploy.adaptation import adapt
from dmil_deploy.deploy.bundle import BundleError, initialised_bundle, load_bundle
from dmil_deploy.deploy.hierarchy_policy import meta_trained_policy
from dmil_deploy.embodiments import FRANKA_KITCHEN, PANDA_ROBOSUITE
from dmil_deploy.envs import synthetic
from dmil_deploy.settings import AdaptSettings, InputError
from dmil_deploy.train.export import export_checkpoint


@pytest.fixture(scope="module")
def bundle_dir(synthetic_bundle):
    return synthetic_bundle("syn-model", steps=250, demos=20)


@pytest.fixture
def bundle(bundle_dir):
    return load_bundle(bundle_dir)


def held_out_demos(n: int, seed: int = 7) -> list[Demo]:
    rng = np.random.default_rng(seed)
    return [synthetic.rollout_expert(synthetic.test_tasks()[0], rng) for _ in range(n)]


def copy_bundle(src, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(src, dst)
    return dst


# ---------------------------------------------------------------------------------------------------- bundles


def test_spec_carries_what_the_protocol_needs(bundle) -> None:
    spec = bundle.spec
    assert spec["format"] == "dmil-bundle/1" and spec["name"] == "syn-model"
    assert spec["embodiment"] == "point-mass-synthetic/1" and (spec["obs_dim"], spec["act_dim"]) == (2, 2)
    assert spec["obs_keys"] == [{"key": "pos", "dim": 2}] and spec["channels"] == {
        "motion": [0, 1], "gripper": [], "kinds": ["delta", "delta"], "readings": [None, None]
    }
    assert spec["hold_action"] == [0.0, 0.0] and spec["num_skills"] == 3
    for key in ("normalization", "control_rate_hz", "adaptation", "training_config", "architecture"):
        assert key in spec
    assert {"suite", "code_version", "date", "checkpoint_step"} <= set(spec["provenance"])


def test_round_trip_and_onnx_match_torch(bundle, bundle_dir) -> None:
    policy = meta_trained_policy(bundle)
    demo = held_out_demos(1)[0]
    rng = np.random.default_rng(0)
    states = np.concatenate([demo.observations, rng.uniform(-1.5, 1.5, (200, 2)).astype(np.float32)])
    # The library's own hierarchy (normalise, act, de-normalise, clip) ...
    a_ref, z_ref = hierarchy_actions(bundle.model, bundle.params, torch.from_numpy(bundle.normalizer.norm_obs(states)))
    a_ref = np.clip(bundle.normalizer.denorm_act(a_ref.numpy()), bundle.act_low, bundle.act_high)
    # ... the bundle's ONNX graph, on onnxruntime alone ...
    session = ort.InferenceSession(str(bundle_dir / "hierarchy.onnx"), providers=["CPUExecutionProvider"])
    a_onnx, z_onnx, probs = session.run(None, {"observation": states})
    np.testing.assert_allclose(a_onnx, a_ref, atol=1e-5)
    assert (z_onnx == z_ref.numpy()).all() and np.allclose(probs.sum(1), 1.0, atol=1e-6)
    # ... and every runtime backend.
    for backend in ("numpy", "onnxruntime", "torch"):
        fwd = policy.raw_forward(backend)
        got = np.array([fwd(s)[0] for s in states])
        np.testing.assert_allclose(got, a_ref, atol=1e-5, err_msg=backend)
    again = meta_trained_policy(load_bundle(bundle_dir))
    assert np.array_equal(again.act_batch(states)[0], policy.act_batch(states)[0])


def test_actions_are_clipped_to_the_bounds(bundle) -> None:
    policy = meta_trained_policy(bundle)
    far = np.array([[50.0, -50.0], [-80.0, 90.0]], np.float32)
    for obs in far:
        action, _ = policy.act(obs)
        assert np.all(action >= bundle.act_low - 1e-7) and np.all(action <= bundle.act_high + 1e-7)


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda d: (d / "hierarchy.onnx").unlink(), r"missing file\(s\) \['hierarchy.onnx'\]"),
        (lambda d: (d / "policy.pkl").write_bytes(pickle.dumps({"a": 1})), r"unexpected file\(s\) \['policy.pkl'\]"),
        (lambda d: _edit_spec(d, format="dmil-bundle/9"), r"unknown format version 'dmil-bundle/9'"),
        (lambda d: _edit_spec(d, obs_dim=5), "disagree with obs_dim/act_dim"),
        (lambda d: _edit_spec(d, num_skills=4), r"shapes disagree with the spec \(obs_dim=2, act_dim=2, K=4\)"),
        (lambda d: _edit_weights(d, nan=True), r"NaN or inf in \['high.net.0.weight'\]"),
        (lambda d: _edit_weights(d, drop=True), "tensor names do not match"),
        (lambda d: (d / "weights.safetensors").write_bytes(pickle.dumps({"w": np.zeros(3)})), "not a safetensors file"),
        (lambda d: (d / "spec.json").write_text("{not json"), "not valid JSON"),
        (lambda d: _edit_spec(d, obs_limits={"low": [0.0], "high": [1.0]}), "obs_limits must be 2 values"),
        (lambda d: _edit_spec(d, obs_limits={"low": [1.0, 0.0], "high": [0.0, 1.0]}), "low <= high"),
    ],
)
def test_bundle_refusals(bundle_dir, tmp_path, damage, message) -> None:
    d = copy_bundle(bundle_dir, tmp_path)
    damage(d)
    with pytest.raises(BundleError, match=message):
        load_bundle(d)


def _edit_spec(d, **changes) -> None:
    spec = json.loads((d / "spec.json").read_text())
    spec.update(changes)
    if "num_skills" in changes:
        spec["training_config"]["num_skills"] = changes["num_skills"]
    (d / "spec.json").write_text(json.dumps(spec))


def _edit_weights(d, nan: bool = False, drop: bool = False) -> None:
    tensors = load_file(str(d / "weights.safetensors"))
    if nan:
        tensors["high.net.0.weight"][0, 0] = float("nan")
    if drop:
        tensors.pop("skills.biases.0")
    save_file(tensors, str(d / "weights.safetensors"))


def test_observation_limits_keep_a_least_margin_per_slot_kind_within_the_physical_range() -> None:
    """A quaternion that never turned in training (std at the 1e-3 floor) gets limits 0.1 past its range, not 0.01;
    no limit reaches past [-1, 1]; a slot without a kind keeps the training range +- 10 stds."""
    from dmil_deploy.data.demos import Normalizer
    from dmil_deploy.deploy.bundle import obs_limits_of
    from dmil_deploy.embodiments import Embodiment

    emb = Embodiment("toy", (("pos", 2), ("quat", 4)), ("a",), (0,), (), (0.0,), obs_kinds=(("quat", "quaternion"),))
    bounds = {"low": [0.0, 0.0, 1.0, -0.02, 0.0, -0.5], "high": [1.0, 0.0, 1.0, 0.05, 0.0, 0.5]}
    std = np.array([0.2, 0.001, 0.001, 0.001, 0.001, 0.3], np.float32)
    norm = Normalizer(np.zeros(6, np.float32), std, np.zeros(1, np.float32), np.ones(1, np.float32))
    lim = obs_limits_of(bounds, norm, 10.0, emb)
    low, high = np.array(lim["low"]), np.array(lim["high"])
    np.testing.assert_allclose(low[:2], [-2.0, -0.01], rtol=1e-6)  # no kind: the std rule alone
    np.testing.assert_allclose(high[:2], [3.0, 0.01], rtol=1e-6)
    np.testing.assert_allclose(low[2:5], [0.9, -0.12, -0.1], rtol=1e-6)  # the least margin
    np.testing.assert_allclose(high[2:5], [1.0, 0.15, 0.1], rtol=1e-6)  # ... but never past 1 (the w of identity)
    np.testing.assert_allclose([low[5], high[5]], [-1.0, 1.0])  # 10 stds would reach -3.5 / 3.5
    assert lim["kinds"] == {"quat": {"kind": "quaternion", "least_margin": 0.1, "low": -1.0, "high": 1.0}}
    same = obs_limits_of(bounds, norm, 10.0, None)
    assert same["low"][:2] == lim["low"][:2] and "kinds" not in same
    with pytest.raises(ValueError, match="slots it does not have"):
        Embodiment("toy", (("pos", 2),), ("a",), (0,), (), (0.0,), obs_kinds=(("quat", "quaternion"),))
    with pytest.raises(ValueError, match="unknown slot kinds"):
        Embodiment("toy", (("pos", 2),), ("a",), (0,), (), (0.0,), obs_kinds=(("pos", "colour"),))


def test_initialised_bundle_loads_and_says_it_is_untrained(tmp_path) -> None:
    """The helper that loop tests and benchmarks serve: a valid bundle of the embodiment's size, marked untrained."""
    path = initialised_bundle(tmp_path / "panda-init", make_config("cpu", hidden=16, depth=1), PANDA_ROBOSUITE)
    loaded = load_bundle(path)
    assert loaded.spec["name"] == "panda-init" and loaded.spec["provenance"]["initialised_weights"] is True
    assert (loaded.spec["obs_dim"], loaded.spec["act_dim"]) == (PANDA_ROBOSUITE.obs_dim, len(PANDA_ROBOSUITE.act_names))
    action, _ = meta_trained_policy(loaded).act(np.zeros(PANDA_ROBOSUITE.obs_dim, np.float32))
    assert action.shape == (len(PANDA_ROBOSUITE.act_names),) and np.all(np.abs(action) <= 1.0)


def test_a_bundle_for_another_layout_of_its_embodiment_is_refused(tmp_path) -> None:
    """A bundle with the old Panda layout (unversioned, as bundles were written before) is refused by the loader and
    by the server, naming both versions; one naming the current version with other obs_keys names the slot."""
    first = (("robot0_proprio-state", 50), ("object_a_pose", 7), ("object_b_pose", 7), ("articulation", 2))
    old = replace(PANDA_ROBOSUITE, version=1, obs_keys=first, obs_kinds=(), obs_frames=(), obs_previous=(),
                  action_model=None)  # the first Panda bundles: 66-d, before slots had frames
    path = initialised_bundle(tmp_path / "panda-v1", make_config("cpu", hidden=16, depth=1), old)
    spec = json.loads((path / "spec.json").read_text())
    (path / "spec.json").write_text(json.dumps({**spec, "embodiment": "panda-robosuite"}))
    mismatch = rf"made for panda-robosuite/1 \(66-d observation\), but this package's .* is {PANDA_ROBOSUITE.key}"
    with pytest.raises(BundleError, match=mismatch):
        load_bundle(path)
    server = ServerProcess([str(path)], tmp_path / "state")  # loopback only
    with pytest.raises(RuntimeError, match="dmil-server exited") as exited:
        server.wait_ready(timeout=60)
    server.log.close()
    assert re.search(mismatch, str(exited.value)), str(exited.value)[-2000:]
    swapped = list(PANDA_ROBOSUITE.obs_keys)
    swapped[0], swapped[1] = swapped[1], swapped[0]
    relabelled = replace(PANDA_ROBOSUITE, obs_keys=tuple(swapped))
    with pytest.raises(BundleError, match=f"names {PANDA_ROBOSUITE.key} but its obs_keys disagree .* from slot 0"):
        load_bundle(initialised_bundle(tmp_path / "swapped", make_config("cpu", hidden=16, depth=1), relabelled))


def test_export_refuses_a_non_empty_directory(bundle_dir, tmp_path) -> None:
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "keep.txt").write_text("mine")
    ckpt = bundle_dir.parent / "ckpt"
    with pytest.raises(BundleError, match="exists and is not empty"):
        export_checkpoint(ckpt, tmp_path / "x")
    assert (tmp_path / "x" / "keep.txt").read_text() == "mine"


# ---------------------------------------------------------------------------------------------------- adaptation


def bc_loss(policy, demo: Demo) -> float:
    actions, _ = policy.act_batch(demo.observations)
    return float(np.mean((actions - demo.actions) ** 2))


@pytest.mark.outcome
def test_adaptation_lowers_held_out_loss_and_is_deterministic(bundle) -> None:
    support, query = held_out_demos(2)
    policy = adapt(bundle, [support], AdaptSettings(seed=3))
    assert bc_loss(policy, query) < 0.5 * bc_loss(meta_trained_policy(bundle), query)
    report = policy.report
    assert report.high_loss_after < report.high_loss_before and report.low_loss_after < report.low_loss_before
    assert report.demos == 1 and report.demo_steps == len(support) and report.wall_time_s > 0
    assert abs(sum(report.skill_usage) - 1) < 1e-6 and 0 <= report.switch_rate <= 1
    twice = adapt(bundle, [support], AdaptSettings(seed=3))
    for part in ("high", "skills"):
        a, b = getattr(policy.params, part), getattr(twice.params, part)
        assert all(torch.equal(a[n], b[n]) for n in a)


def test_adaptation_on_windows_cuts_each_demonstration_into_consecutive_rows(bundle) -> None:
    from dmil_deploy.deploy.adaptation import windows

    support, query = held_out_demos(2)
    cut = windows([support], 7)
    assert [len(w) for w in cut] == [7] * (len(support) // 7) + ([len(support) % 7] if len(support) % 7 else [])
    np.testing.assert_array_equal(np.concatenate([w.observations for w in cut]), support.observations)
    windowed = adapt(bundle, [support], AdaptSettings(window=7))
    assert windowed.report.demo_steps == len(support)  # the same steps, in other rows
    assert bc_loss(windowed, query) < 0.5 * bc_loss(meta_trained_policy(bundle), query)
    assert windowed.report.high_loss_before != adapt(bundle, [support]).report.high_loss_before  # continuity cut
    for bad in (1, 2001, 2.5):
        with pytest.raises(InputError, match=r"window must be an integer in \[2, 2000\]"):
            AdaptSettings(window=bad).check()


@pytest.mark.parametrize(
    ("before", "after", "others", "refused"),
    [
        ((1.0, 1.0), (0.5, 0.3), (0.1,), False),  # ordinary
        ((1.0, 1.0), (2.0, 9.9), (), False),  # a re-assignment may raise the loss a little; not divergence
        ((1.0, 1.0), (1.0, 10.5), (), True),  # more than 10-fold
        ((1.0, 80.0), (1.0, 1e15), (), True),
        ((1.0, 1.0), (float("nan"), 0.5), (), True),
        ((1.0, 1.0), (0.5, 0.5), (float("inf"),), True),  # a non-finite skill usage or switch rate
    ],
)
def test_the_divergence_guard_on_crafted_losses(before, after, others, refused) -> None:
    from dmil_deploy.deploy.adaptation import check_converged

    if not refused:
        check_converged(before, after, others)
        return
    with pytest.raises(InputError, match=r"diverged.*nothing installed") as err:
        check_converged(before, after, others)
    assert err.value.code == "diverged"


def test_the_divergence_guard_on_crafted_weights(bundle) -> None:
    from dmil_deploy.deploy.adaptation import check_finite_params

    check_finite_params(bundle.params, "the weights")
    name = next(iter(bundle.params.skills))
    bad = type(bundle.params)(bundle.params.high, {**bundle.params.skills, name: bundle.params.skills[name] * np.nan})
    with pytest.raises(InputError, match=rf"skills.{re.escape(name)}.*nothing installed") as err:
        check_finite_params(bad, "the adapted weights")
    assert err.value.code == "diverged"


def test_adaptation_leaves_the_bundle_unchanged(bundle) -> None:
    before = {n: t.detach().clone() for n, t in bundle.model.state_dict().items()}
    adapt(bundle, held_out_demos(1))
    assert all(torch.equal(before[n], t) for n, t in bundle.model.state_dict().items())


@pytest.mark.parametrize("levels", ["high", "low", "both"])
def test_adaptation_can_be_limited_to_one_level(bundle, levels) -> None:
    """levels='low' adapts the sub-skills only (the high level stays the meta-trained one), 'high' the reverse."""
    policy = adapt(bundle, held_out_demos(1), AdaptSettings(steps=5, levels=levels))
    same = lambda a, b: all(torch.equal(a[n], b[n]) for n in a)  # noqa: E731
    assert same(policy.params.high, bundle.params.high) == (levels == "low")
    assert same(policy.params.skills, bundle.params.skills) == (levels == "high")
    assert policy.report.levels == levels


def test_unknown_adaptation_levels_are_refused(bundle) -> None:
    with pytest.raises(InputError, match="levels must be 'both', 'high' or 'low'"):
        adapt(bundle, held_out_demos(1), AdaptSettings(levels="middle"))


def _demo(obs, act) -> Demo:
    return Demo(np.asarray(obs, np.float32), np.asarray(act, np.float32))


@pytest.mark.parametrize(
    ("make", "code", "message"),
    [
        (lambda d: [], "empty", "no demonstrations"),
        (lambda d: [_demo(np.zeros((0, 2)), np.zeros((0, 2)))], "empty", "has no steps"),
        (lambda d: [_demo(np.zeros((10, 3)), np.zeros((10, 2)))], "bad_size", "expects obs_dim=2"),
        (lambda d: [_demo(d.observations, np.zeros((len(d), 4)))], "bad_size", "expects act_dim=2"),
        (
            lambda d: [_demo(np.where(np.arange(len(d))[:, None] == 5, np.nan, d.observations), d.actions)],
            "non_finite",
            "first at step 5",
        ),
        (
            lambda d: [_demo(d.observations, np.full_like(d.actions, np.inf))],
            "non_finite",
            "actions contain NaN or inf",
        ),
        (lambda d: [_demo(d.observations[:1], d.actions[:1])], "too_short", "at least 2"),
        (lambda d: [_demo(np.zeros((2001, 2)), np.zeros((2001, 2)))], "too_long", "at most 2000"),
        (lambda d: [_demo(d.observations, d.actions + 5.0)], "out_of_bounds", "outside"),
        (lambda d: [([[0, 0], [1]], [[0, 0], [0, 0]])], "bad_shape", "demonstration 0"),
    ],
)
def test_bad_demonstrations_are_refused_before_any_work(bundle, make, code, message) -> None:
    with pytest.raises(InputError, match=message) as info:
        adapt(bundle, make(held_out_demos(1)[0]))
    assert info.value.code == code


def test_out_of_bounds_actions_can_be_clipped_with_a_warning(bundle) -> None:
    d = held_out_demos(1)[0]
    with pytest.warns(UserWarning, match="clipped 2 demonstration action values"):
        policy = adapt(
            bundle,
            [_demo(d.observations, np.where(np.arange(len(d))[:, None] == 3, 9.0, d.actions))],
            AdaptSettings(clip_actions=True),
        )
    assert policy.report.clipped_actions == 2


def test_bad_observations_are_refused(bundle) -> None:
    policy = meta_trained_policy(bundle)
    with pytest.raises(InputError, match=r"expected \(2,\)") as info:
        policy.act(np.zeros(3))
    assert info.value.code == "bad_size"
    with pytest.raises(InputError, match="NaN or inf") as info:
        policy.act(np.array([0.0, np.nan]))
    assert info.value.code == "non_finite"


def test_backend_is_measured_and_can_be_overridden(bundle) -> None:
    policy = meta_trained_policy(bundle)
    assert set(policy.backend_timings_us) == {"numpy", "onnxruntime", "torch"}
    assert policy.backend == min(policy.backend_timings_us, key=policy.backend_timings_us.get)
    assert meta_trained_policy(bundle, backend="torch").backend == "torch"
    with pytest.raises(ValueError, match="unknown backend"):
        meta_trained_policy(bundle, backend="tpu")


def test_adapted_policy_saves_as_a_bundle_that_onnxruntime_runs_alone(bundle, tmp_path) -> None:
    support, query = held_out_demos(2)
    policy = adapt(bundle, [support])
    out = policy.save(tmp_path / "adapted")
    spec = json.loads((out / "spec.json").read_text())
    assert spec["provenance"]["adapted_from"]["name"] == "syn-model"
    assert spec["provenance"]["demonstration_digest"] == policy.report.demo_digest
    session = ort.InferenceSession(str(out / "hierarchy.onnx"), providers=["CPUExecutionProvider"])
    actions, skills, _ = session.run(None, {"observation": query.observations})
    expected, expected_skills = policy.act_batch(query.observations)
    np.testing.assert_allclose(actions, expected, atol=1e-5)
    assert (skills == expected_skills).all()
    reloaded = meta_trained_policy(load_bundle(out))
    np.testing.assert_array_equal(reloaded.act_batch(query.observations)[0], expected)


def test_real_demo_states_batch_helper_matches(bundle) -> None:
    """act() on each state equals act_batch() on all of them (the two code paths agree)."""
    policy = meta_trained_policy(bundle)
    demo = held_out_demos(1)[0]
    single = np.array([policy.act(o)[0] for o in demo.observations])
    np.testing.assert_allclose(single, policy.act_batch(demo.observations)[0], atol=1e-5)
    assert demos_to_batch([demo], bundle.normalizer).obs.shape == (1, len(demo), 2)


def test_a_spec_with_keys_this_version_does_not_know_still_loads(bundle_dir, tmp_path) -> None:
    """A bundle written by a newer version: unknown keys at the top level, in training_config (its adaptation
    settings too) and in adaptation are ignored. The shipped bundles (written before soft_temperature was recorded
    in adaptation) load."""
    newer = tmp_path / "newer"
    shutil.copytree(bundle_dir, newer)
    spec = json.loads((newer / "spec.json").read_text())
    spec["a_future_field"] = {"x": 1}
    spec["training_config"]["a_future_option"] = 3
    spec["training_config"]["adapt"]["a_future_adapt_option"] = 1
    spec["adaptation"]["a_future_setting"] = "on"
    (newer / "spec.json").write_text(json.dumps(spec))
    demo = held_out_demos(1)[0]
    expected = adapt(load_bundle(bundle_dir), [demo]).act_batch(demo.observations)[0]
    np.testing.assert_array_equal(adapt(load_bundle(newer), [demo]).act_batch(demo.observations)[0], expected)
    for name in ("metaworld-ml10", "metaworld-ml45", "panda", "kitchen"):
        shipped = load_bundle(Path(__file__).resolve().parents[1] / "bundles" / name)
        assert shipped.obs_dim in (39, PANDA_ROBOSUITE.obs_dim, FRANKA_KITCHEN.obs_dim)
        assert shipped.limits.obs_low.shape == (shipped.obs_dim,)


def test_reexport_records_a_chosen_test_time_schedule_and_evaluation_reads_bundles(tmp_path) -> None:
    from dmil_deploy.deploy.bundle import reexport_bundle
    from dmil_deploy.embodiments import generic
    from dmil_deploy.eval.fewshot import training_record
    from dmil_deploy.train.export import load_policy_source

    source = initialised_bundle(tmp_path / "base", make_config("cpu", hidden=8, depth=1), generic(3, 2))
    chosen = {"steps": 20, "lr": None, "chosen_on": "validation tasks"}
    out = load_bundle(reexport_bundle(source, tmp_path / "scheduled", schedule=chosen))
    assert (out.spec["adaptation"]["steps"], out.spec["adaptation"]["lr"]) == (
        20,
        load_bundle(source).spec["adaptation"]["lr"],
    )
    assert out.spec["provenance"]["schedule"] == {"before": {"steps": 50, "lr": 0.05}, "chosen_on": "validation tasks"}
    with pytest.raises(BundleError, match=r"not \['steps_per_demo'\]"):
        reexport_bundle(source, tmp_path / "bad", schedule={"steps_per_demo": 3})
    windowed = load_bundle(reexport_bundle(source, tmp_path / "windowed", schedule={"window": 7, "chosen_on": "x"}))
    assert windowed.spec["adaptation"]["window"] == 7  # adaptation cuts the demonstrations into 7-step rows
    rng = np.random.default_rng(0)
    demo = Demo(rng.normal(0, 0.5, (30, 3)).astype(np.float32), rng.uniform(-0.5, 0.5, (30, 2)).astype(np.float32))
    assert adapt(windowed, [demo]).report.high_loss_before == adapt(load_bundle(source), [demo], AdaptSettings(
        window=7)).report.high_loss_before  # fmt: skip
    assert adapt(windowed, [demo], AdaptSettings(window=30)).report.high_loss_before == adapt(
        load_bundle(source), [demo]).report.high_loss_before  # a request's window over the bundle's  # fmt: skip
    assert adapt(windowed, [demo]).report.high_loss_before != adapt(load_bundle(source), [demo]).report.high_loss_before
    assert load_policy_source(tmp_path / "scheduled").spec["adaptation"]["steps"] == 20
    assert training_record(tmp_path / "scheduled")["bundle_adaptation"]["steps"] == 20
