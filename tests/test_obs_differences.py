"""Observation differences inside the model (`--obs-differences`): slots subtracted from slots (an object relative to
the hand), computed from the raw observation, normalised, appended to the normalised observation, and folded into
the serving graph's first layers like the normalisation, so every backend computes the model the trainer trained."""

from __future__ import annotations

import numpy as np
import pytest

from dmil_deploy.algo.config import make_config
from dmil_deploy.algo.dmil import hierarchy_actions
from dmil_deploy.data.demos import Demo, Normalizer
from dmil_deploy.deploy.adaptation import adapt
from dmil_deploy.deploy.bundle import load_bundle
from dmil_deploy.deploy.hierarchy_policy import HierarchyPolicy
from dmil_deploy.embodiments import Embodiment
from dmil_deploy.train.export import export_checkpoint
from dmil_deploy.train.trainer import Trainer

REACHER = Embodiment(
    name="test-reacher", obs_keys=(("hand", 2), ("target", 2), ("speed", 1)), act_names=("dx", "dy"),
    motion_channels=(0, 1), gripper_channels=(), hold_action=(0.0, 0.0),
)  # fmt: skip
PAIRS = ["target-hand"]


def reach_demos(rng: np.random.Generator, count: int) -> list[Demo]:
    """A hand moving toward a target: the action is the clipped difference, which the features make linear."""
    demos = []
    for _ in range(count):
        hand, target, obs, act = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2), [], []
        for _ in range(20):
            a = np.clip(target - hand, -0.2, 0.2)
            obs.append(np.r_[hand, target, np.linalg.norm(a)])
            act.append(a)
            hand = hand + a
        demos.append(Demo(np.array(obs), np.array(act)))
    return demos


def test_difference_rows_and_refusals() -> None:
    rows = REACHER.difference_matrix(PAIRS)
    assert rows.tolist() == [[-1, 0, 1, 0, 0], [0, -1, 0, 1, 0]]
    for bad, message in [("target+hand", "give PLUS-MINUS"), ("target-elbow", "give PLUS-MINUS"),
                         ("speed-hand", "the slots have 1 and 2 values")]:  # fmt: skip
        with pytest.raises(ValueError, match=message):
            REACHER.difference_matrix([bad])


def test_features_are_normalised_appended_and_round_trip() -> None:
    demos = reach_demos(np.random.default_rng(0), 4)
    norm = Normalizer.fit(demos, features=REACHER.difference_matrix(PAIRS))
    assert norm.in_dim == 7
    obs = demos[0].observations
    z = norm.norm_obs(obs)
    assert np.allclose(z[:, :5], (obs - norm.obs_mean) / norm.obs_std)
    rel = obs[:, 2:4] - obs[:, 0:2]
    assert np.allclose(z[:, 5:], (rel - norm.feat_mean) / norm.feat_std, atol=1e-6)
    p, q = norm.obs_affine()
    assert np.allclose(obs.astype(np.float64) @ p.T + q, z, atol=1e-5)
    again = Normalizer.from_dict(norm.to_dict())
    assert (
        np.array_equal(again.norm_obs(obs), z)
        and Normalizer.from_dict(Normalizer.fit(demos).to_dict()).features is None
    )


def test_a_model_with_features_trains_exports_and_every_backend_agrees(tmp_path) -> None:
    rng = np.random.default_rng(1)
    tasks = {f"reach-{i}": reach_demos(rng, 6) for i in range(3)}
    cfg = make_config("synthetic", hidden=16, depth=1, steps=4, tasks_per_step=2, obs_differences=PAIRS,
                      adapt={"steps": 5, "lr": 0.05})  # fmt: skip
    extra = {"embodiment": REACHER.key, "embodiment_definition": REACHER.to_file_dict()}
    Trainer(cfg, tasks, out_dir=tmp_path / "run", extra=extra, progress=False).train()
    bundle = load_bundle(export_checkpoint(tmp_path / "run", tmp_path / "bundle"))
    assert bundle.spec["obs_features"] == PAIRS and bundle.normalizer.in_dim == 7 and bundle.obs_dim == 5
    demo = reach_demos(np.random.default_rng(2), 1)[0]
    policy = adapt(bundle, [demo])
    obs = demo.observations
    import torch

    reference, _ = hierarchy_actions(
        bundle.model, policy.params, torch.from_numpy(policy.bundle.normalizer.norm_obs(obs))
    )
    expected = np.clip(bundle.normalizer.denorm_act(reference.detach().numpy()), bundle.act_low, bundle.act_high)
    for backend in ("numpy", "onnxruntime", "torch"):  # each the folded graph; the trainer's model above
        served = HierarchyPolicy(bundle, policy.params, backend=backend)
        actions = np.stack([served.act(o)[0] for o in obs])
        assert np.allclose(actions, expected, atol=1e-4), backend
    saved = load_bundle(policy.save(tmp_path / "adapted"))  # hierarchy.onnx itself, by onnxruntime alone
    import onnxruntime as ort

    onnx_actions = ort.InferenceSession(str(saved.path / "hierarchy.onnx")).run(["action"], {"observation": obs})[0]
    assert np.allclose(onnx_actions, expected, atol=1e-4)
    with pytest.raises(ValueError, match="names no embodiment"):
        Trainer(cfg, tasks, out_dir=tmp_path / "no-emb", extra={}, progress=False)
