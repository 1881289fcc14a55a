"""Future-state conditioning (`--future-horizon H`): the networks' input [observation, its state H steps ahead], the
lookup in the adapted demonstrations while acting (nearest state, never back, H ahead), the normalisation folded
into the serving graph over both, and a bundle that carries the lookup's demonstrations so that it acts the same
when loaded, on every backend."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dmil_deploy.algo.config import make_config
from dmil_deploy.data.demos import Demo, Normalizer
from dmil_deploy.data.future import FutureLookup, conditioned, own_future
from dmil_deploy.deploy.adaptation import adapt
from dmil_deploy.deploy.bundle import BundleError, load_bundle
from dmil_deploy.deploy.graph import onnx_disagreement
from dmil_deploy.deploy.hierarchy_policy import meta_trained_policy
from dmil_deploy.envs import synthetic
from dmil_deploy.settings import AdaptSettings, InputError
from dmil_deploy.train.export import export_checkpoint
from dmil_deploy.train.trainer import Trainer

HORIZON = 5
LOOKUPS = ("step", "episode")


def test_the_normaliser_reads_the_condition_with_its_dimensions_statistics_and_folds_exactly() -> None:
    rng = np.random.default_rng(0)
    demos = [Demo(rng.normal(3, 2, (30, 4)), rng.normal(0, 1, (30, 2))) for _ in range(3)]
    for features in (None, np.array([[1.0, -1.0, 0.0, 0.0]], np.float32)):
        norm = Normalizer.fit(demos, features=features)
        norm.condition = np.array([1, 3])
        x = np.hstack([rng.normal(3, 2, (5, 4)), rng.normal(3, 2, (5, 2))]).astype(np.float32)
        z = norm.norm_obs(x)
        assert z.shape == (5, norm.in_dim) and norm.input_dim == 6
        np.testing.assert_allclose(z[:, -2:], (x[:, 4:] - norm.obs_mean[[1, 3]]) / norm.obs_std[[1, 3]], rtol=1e-6)
        p, q = norm.obs_affine()
        np.testing.assert_allclose(x.astype(np.float64) @ p.T + q, z, rtol=1e-5, atol=1e-5)
        again = Normalizer.from_dict(json.loads(json.dumps(norm.to_dict())))
        np.testing.assert_array_equal(again.norm_obs(x), z)


def test_training_pairs_each_state_with_its_own_future() -> None:
    obs = np.arange(10, dtype=np.float32)[:, None] * np.ones((1, 3), np.float32)
    future = own_future(obs, 3, np.array([0, 2]))
    assert future[:, 0].tolist() == [3, 4, 5, 6, 7, 8, 9, 9, 9, 9]  # the last state near the end
    (demo,) = conditioned([Demo(obs, np.zeros((10, 1)))], 3, np.array([0, 2]))
    assert demo.observations.shape == (10, 5) and demo.observations[2, 3:].tolist() == [5.0, 5.0]


def test_the_lookup_follows_the_demonstration_forward_within_its_window() -> None:
    states = np.arange(100, dtype=np.float32)[:, None]
    lookup = FutureLookup([states], np.array([0]), HORIZON, np.ones(1, np.float32), window=10)
    assert lookup.condition(np.array([3.2]))[0] == 3 + HORIZON
    assert lookup.condition(np.array([1.0]))[0] == 3 + HORIZON  # never back past the index used
    assert lookup.condition(np.array([80.0]))[0] == 12 + HORIZON  # at most a window ahead per step
    assert lookup.condition(np.array([99.0]))[0] == 21 + HORIZON
    lookup.reset()
    assert lookup.condition(np.array([0.0]))[0] == HORIZON
    end = FutureLookup([states[:4]], np.array([0]), HORIZON, np.ones(1, np.float32))
    assert end.condition(np.array([3.0]))[0] == 3  # the last state once the demonstration is over


def test_by_step_the_nearest_of_several_demonstrations_gives_the_condition() -> None:
    a, b = np.zeros((20, 2), np.float32), np.ones((20, 2), np.float32) * 10
    a[:, 0], b[:, 0] = np.arange(20), 100 + np.arange(20)
    lookup = FutureLookup([a, b], np.array([0, 1]), 2, np.ones(2, np.float32), select="step")
    assert lookup.condition(np.array([101.0, 10.0]))[0] == 103  # b's state 1, then 2 ahead
    # a's index moved on meanwhile to its state nearest that observation (its last), and never goes back
    assert lookup.last == [19, 1] and lookup.condition(np.array([4.0, 0.0]))[0] == 19


def test_the_episode_select_follows_the_demonstration_nearest_over_the_episode() -> None:
    a = np.arange(20, dtype=np.float32)[:, None]
    b = a + 0.6  # the same motion, a little further on at each step
    step, episode = (FutureLookup([a, b], np.array([0]), 2, np.ones(1, np.float32), select=s) for s in LOOKUPS)
    assert step.condition(np.array([0.0]))[0] == episode.condition(np.array([0.0]))[0] == 2  # a, nearest so far
    # b is nearer at this step (0.1 against 0.5), a over the episode (0.5 against 0.7)
    assert step.condition(np.array([1.5]))[0] == pytest.approx(3.6)
    assert episode.condition(np.array([1.5]))[0] == 3
    assert episode.condition(np.array([2.6]))[0] == pytest.approx(4.6)  # now b over the episode too (0.7 < 0.9)
    episode.reset()
    assert episode.travelled.tolist() == [0.0, 0.0] and episode.condition(np.array([0.0]))[0] == 2
    with pytest.raises(ValueError, match="select must be one of"):
        FutureLookup([a], np.array([0]), 2, np.ones(1, np.float32), select="nearest")
    with pytest.raises(InputError, match="lookup must be 'step' or 'episode'"):
        AdaptSettings(lookup="nearest").check()


@pytest.fixture(scope="module")
def conditioned_bundle(tmp_path_factory):
    root = tmp_path_factory.mktemp("future")
    cfg = synthetic.synthetic_config(steps=30, seed=0, future_horizon=HORIZON)
    tasks = synthetic.make_dataset(synthetic.train_tasks(), 4, seed=0)
    Trainer(cfg, tasks, out_dir=root / "run", extra={"env": "synthetic", "suite": "synthetic"}, progress=False).train()
    return export_checkpoint(root / "run", root / "bundle")


def a_demo(seed: int = 5) -> Demo:
    return next(iter(synthetic.make_dataset(synthetic.test_tasks()[:1], 1, seed=seed).values()))[0]


def test_a_conditioned_bundle_records_its_horizon_and_its_graph_takes_the_condition(conditioned_bundle) -> None:
    import onnxruntime as ort

    bundle = load_bundle(conditioned_bundle)
    assert bundle.spec["conditioning"] == {"horizon": HORIZON, "window": 20, "select": "episode"}
    assert bundle.normalizer.condition.tolist() == list(range(bundle.obs_dim))  # default: every slot
    session = ort.InferenceSession(str(conditioned_bundle / "hierarchy.onnx"), providers=["CPUExecutionProvider"])
    assert session.get_inputs()[0].shape == ["batch", 2 * bundle.obs_dim]
    assert onnx_disagreement(conditioned_bundle / "hierarchy.onnx", bundle.params, bundle.normalizer,
                             bundle.limits) is None  # fmt: skip


def test_every_backend_acts_alike_and_a_saved_adaptation_acts_the_same_when_loaded(conditioned_bundle, tmp_path):
    bundle, demo = load_bundle(conditioned_bundle), a_demo()
    episodes = {}
    for backend in ("numpy", "torch", "onnxruntime"):
        policy = adapt(bundle, [demo], backend=backend)
        policy.reset()
        episodes[backend] = np.array([policy.act(o)[0] for o in demo.observations])
        assert policy.lookup.last == [len(demo) - 1]  # it followed the demonstration to its end
    np.testing.assert_allclose(episodes["numpy"], episodes["torch"], atol=1e-5)
    np.testing.assert_allclose(episodes["onnxruntime"], episodes["torch"], atol=1e-5)
    actions, _ = policy.act_batch(demo.observations)  # one episode from its start, the policy's own not moved
    np.testing.assert_allclose(actions, episodes["torch"], atol=1e-5)

    loaded = meta_trained_policy(load_bundle(policy.save(tmp_path / "adapted")), "numpy")
    assert loaded.lookup is not None and len(loaded.lookup.states[0]) == len(demo)
    loaded.reset()
    again = np.array([loaded.act(o)[0] for o in demo.observations])
    np.testing.assert_allclose(again, episodes["numpy"], atol=1e-6)

    assert policy.report.lookup == "episode" and loaded.lookup.select == "episode"  # the spec's default
    unadapted = meta_trained_policy(bundle, "numpy")  # no demonstration: the condition is the state itself
    assert unadapted.lookup is None and np.isfinite(unadapted.act(demo.observations[0])[0]).all()


def test_a_spec_whose_conditioning_disagrees_with_its_normaliser_is_refused(conditioned_bundle, tmp_path) -> None:
    import shutil

    for change, message in (
        (lambda s: s.pop("conditioning"), "come together or not at all"),
        (lambda s: s["conditioning"].update(horizon=0), "whole numbers from 1"),
        (lambda s: s["conditioning"].update(select="nearest"), "conditioning.select must be one of"),
        (lambda s: s["conditioning"].update(states=[[[0.0]]]), r"conditioning.states\[0\] must be finite"),
    ):
        broken = tmp_path / f"broken{len(list(tmp_path.iterdir()))}"
        shutil.copytree(conditioned_bundle, broken)
        spec = json.loads((broken / "spec.json").read_text())
        change(spec)
        (broken / "spec.json").write_text(json.dumps(spec))
        with pytest.raises(BundleError, match=message):
            load_bundle(broken)


def test_a_spec_from_before_select_was_recorded_looks_up_by_step(conditioned_bundle, tmp_path) -> None:
    import shutil

    older = tmp_path / "older"
    shutil.copytree(conditioned_bundle, older)
    spec = json.loads((older / "spec.json").read_text())
    del spec["conditioning"]["select"]
    (older / "spec.json").write_text(json.dumps(spec))
    demos = [a_demo(), a_demo(seed=6)]
    assert adapt(load_bundle(older), demos).lookup.select == "step"
    assert adapt(load_bundle(older), demos, AdaptSettings(lookup="episode")).report.lookup == "episode"


def test_the_options_are_checked_before_training(tmp_path) -> None:
    with pytest.raises(ValueError, match="future_slots needs it"):
        make_config("synthetic", future_slots=["state"])
    with pytest.raises(ValueError, match="cannot be combined with randomize_untouched or future_horizon yet"):
        make_config("synthetic", future_horizon=3, inner_demos=1, inner_generate=2)
    tasks = synthetic.make_dataset(synthetic.train_tasks(), 2, seed=0)
    extra = {"embodiment": "point-mass-synthetic/1"}
    cfg = synthetic.synthetic_config(steps=1, future_horizon=3, future_slots=["velocity"])
    with pytest.raises(ValueError, match=r"has no slots \['velocity'\]"):
        Trainer(cfg, tasks, out_dir=tmp_path / "a", extra=extra, progress=False)


@pytest.mark.server
def test_the_server_serves_the_lookup_restarts_it_each_episode_and_keeps_it_across_a_restart(
    conditioned_bundle, tmp_path
) -> None:
    """Through a real server and real Zenoh clients: the served actions are the adapted policy's (two
    demonstrations, looked up by episode), acting on states between theirs as one episode; a second episode (the
    client's reset: a new episode mark) and a stop and resume each start the lookup over; a restarted server serves
    the version with the states and the select it kept."""
    from server_harness import ServerProcess, post

    from dmil_deploy.client import ActClient, RemotePolicy, open_session

    demo, other = a_demo(), a_demo(seed=6)
    bundle = load_bundle(conditioned_bundle)
    n = min(len(demo), len(other))
    walk = 0.5 * (demo.observations[:n] + other.observations[:n])  # between the two: the selects part
    served = {}
    for select in LOOKUPS:
        local = adapt(bundle, [demo, other], AdaptSettings(lookup=select), backend="torch")
        local.reset()
        served[select] = np.array([local.act(o)[0] for o in walk])
    want = served["episode"]
    assert not np.allclose(served["step"], want, atol=1e-3)  # so the restarted server shows which one it kept

    def episode(srv, key: str) -> np.ndarray:
        session = open_session([srv.zenoh_endpoint])
        try:
            policy = RemotePolicy(ActClient(session, "arm", timeout=2.0, reply_key=key))
            policy.reset()
            return np.array([policy.act(o)[0].copy() for o in walk])  # the client reuses its array
        finally:
            session.close()

    state = tmp_path / "state"
    srv = ServerProcess([str(conditioned_bundle)], state).wait_ready()
    try:
        reply = srv.client.adapt("arm", [demo, other], settings={"lookup": "episode"})
        assert reply["report"]["lookup"] == "episode"
        key = reply["reply_key"]
        first = episode(srv, key)
        np.testing.assert_allclose(first, want, atol=1e-4)  # the lookup moved along the demonstration
        np.testing.assert_array_equal(episode(srv, key), first)  # a new mark: from the start again
        session = open_session([srv.zenoh_endpoint])
        try:  # the same episode mark throughout, a stop and resume between two halves
            client = ActClient(session, "arm", timeout=2.0, reply_key=key)
            client.episode = "one"
            half = [client.act(o).action.copy() for o in walk[:10]]
            assert post(srv, "/robots/arm/stop", b"", None)[0] == 200
            assert post(srv, "/robots/arm/resume", b"", None)[0] == 200
            again = [client.act(o).action.copy() for o in walk[:10]]
            np.testing.assert_array_equal(np.array(again), np.array(half))
        finally:
            session.close()
    finally:
        srv.stop()
    srv = ServerProcess([str(conditioned_bundle)], state).wait_ready()
    try:
        np.testing.assert_array_equal(episode(srv, key), first)
    finally:
        srv.stop()
