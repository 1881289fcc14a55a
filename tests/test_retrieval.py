"""Retrieval at adaptation (`settings.retrieve`, Behavior Retrieval's idea): a bundle exported with an index of its
training tasks' segments, the segments nearest to a posted demonstration, their rows in the adaptation batch with
a weight, and the index kept by re-export and by the server's copy of the bundle."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from dmil_deploy.data.demos import Demo, Normalizer
from dmil_deploy.data.format import write_task_file
from dmil_deploy.deploy.adaptation import adapt
from dmil_deploy.deploy.bundle import BundleError, bundle_digest, load_bundle, reexport_bundle
from dmil_deploy.deploy.retrieval import SEGMENT_STEPS, RetrievalOptions, build_index, packed
from dmil_deploy.envs import synthetic
from dmil_deploy.settings import AdaptSettings, InputError
from dmil_deploy.train.export import export_checkpoint
from dmil_deploy.train.trainer import Trainer


def line_demo(start: float, steps: int = 60) -> Demo:
    """A 2-d state moving along x from `start`, its action the step taken."""
    x = start + np.arange(steps, dtype=np.float32) * 0.1
    obs = np.stack([x, np.zeros_like(x)], axis=1)
    return Demo(obs, np.full((steps, 1), 0.1, np.float32))


def test_an_index_holds_whole_segments_of_the_demonstrations_at_most_the_bound() -> None:
    demos = [line_demo(0.0, 60), line_demo(100.0, 45), line_demo(200.0, 10)]  # 3 + 2 + none (too short)
    index = build_index(demos)
    assert index.obs.shape == (5, SEGMENT_STEPS, 2) and index.obs.dtype == np.float16
    np.testing.assert_array_equal(index.obs[3], demos[1].observations[:SEGMENT_STEPS].astype(np.float16))
    bounded = build_index(demos, max_segments=2, seed=3)
    assert len(bounded) == 2 and np.equal(bounded.obs, build_index(demos, 2, seed=3).obs).all()  # the seed's draw
    with pytest.raises(ValueError, match="nothing to index"):
        build_index([line_demo(0.0, 10)])
    with pytest.raises(ValueError, match="float16 cannot store"):
        build_index([line_demo(1e6)])


def test_the_nearest_segments_are_those_along_the_demonstration_nearest_first() -> None:
    demos = [line_demo(start) for start in (0.0, 50.0, 100.0)]
    norm = Normalizer.fit(demos)
    index = build_index(demos).keyed(norm)
    along = line_demo(50.0)
    found, dist = index.nearest(norm, Demo(along.observations[:40], along.actions[:40]), 2)
    assert [d.info["retrieved"] for d in found] == [3, 4]  # the second demonstration's first two segments
    assert dist[0] < 0.1 and dist[0] <= dist[1]  # float16 rounding of the stored states
    found, _ = index.nearest(norm, line_demo(50.0), 100)
    assert len(found) == len(index)  # no more than it holds


def test_retrieved_segments_pack_into_rows_with_a_masked_step_between_them() -> None:
    segments = [line_demo(float(i), SEGMENT_STEPS) for i in range(5)]
    norm = Normalizer.fit(segments)
    batch = packed(segments, norm, 2 * SEGMENT_STEPS + 1, 0.25)
    assert batch.mask.shape == (3, 2 * SEGMENT_STEPS + 1)  # two to a row
    assert float(batch.mask[0, SEGMENT_STEPS]) == 0.0 and float(batch.mask[0, 0]) == 0.25
    assert float(batch.mask.sum()) == pytest.approx(5 * SEGMENT_STEPS * 0.25)
    want = torch.from_numpy(norm.norm_obs(segments[3].observations[0]))
    torch.testing.assert_close(batch.obs[1, SEGMENT_STEPS + 1], want)


@pytest.fixture(scope="module")
def indexed(tmp_path_factory):
    """A small synthetic model trained on data written to disk, exported without and with a retrieval index."""
    root = tmp_path_factory.mktemp("retrieval")
    tasks = synthetic.make_dataset(synthetic.train_tasks(), 4, seed=0)
    (root / "data" / "train").mkdir(parents=True)
    for name, demos in tasks.items():
        write_task_file(root / "data" / "train" / f"{name}.npz", demos)
    (root / "data" / "manifest.json").write_text(json.dumps({"split": {"train": sorted(tasks)}}))
    extra = {"env": "synthetic", "suite": "synthetic", "data": str(root / "data")}
    cfg = synthetic.synthetic_config(steps=20, seed=0)
    Trainer(cfg, tasks, out_dir=root / "run", extra=extra, progress=False).train()
    plain = export_checkpoint(root / "run", root / "plain")
    return plain, export_checkpoint(root / "run", root / "indexed", retrieval=RetrievalOptions(max_segments=40))


def a_demo() -> Demo:
    return next(iter(synthetic.make_dataset(synthetic.test_tasks()[:1], 1, seed=5).values()))[0]


def test_adaptation_retrieves_from_the_bundles_index_with_a_weight(indexed) -> None:
    plain, with_index = (load_bundle(p) for p in indexed)
    data, tasks = str(indexed[1].parent / "data"), len(synthetic.train_tasks())
    record = {"segments": 40, "segment_steps": SEGMENT_STEPS, "data": data, "tasks": tasks}
    assert with_index.spec["retrieval"] == record
    assert with_index.digest != plain.digest and len(with_index.retrieval) == 40
    demo = a_demo()
    alone = adapt(with_index, [demo], backend="torch")
    helped = adapt(with_index, [demo], AdaptSettings(retrieve=6), backend="torch")
    lighter = adapt(with_index, [demo], AdaptSettings(retrieve=6, retrieve_weight=0.1), backend="torch")
    assert alone.report.retrieved is None
    assert helped.report.retrieved["segments"] == 6 and helped.report.retrieved["weight"] == 0.5
    losses = [p.report.low_loss_before for p in (alone, lighter, helped)]
    assert losses[0] != losses[1] != losses[2]  # the segments weigh in, the more the heavier
    obs = demo.observations[0]
    assert not np.allclose(alone.act(obs)[0], helped.act(obs)[0])
    short = adapt(with_index, [demo], AdaptSettings(retrieve=6, window=5), backend="torch")  # rows shorter than
    assert short.report.retrieved["segments"] == 6  # a segment: every row padded to the segments' length
    with pytest.raises(InputError, match="carries no retrieval index") as refused:
        adapt(plain, [demo], AdaptSettings(retrieve=6))
    assert refused.value.code == "retrieval_unavailable"
    for bad in ({"retrieve": -1}, {"retrieve": 513}, {"retrieve_weight": 0.0}, {"retrieve_weight": True}):
        with pytest.raises(InputError, match="retrieve"):
            AdaptSettings(**bad).check()


def test_the_index_survives_re_export_and_is_refused_when_it_does_not_match(indexed, tmp_path) -> None:
    again = load_bundle(reexport_bundle(indexed[1], tmp_path / "again"))
    assert again.spec["retrieval"]["segments"] == 40
    np.testing.assert_array_equal(again.retrieval.obs, load_bundle(indexed[1]).retrieval.obs)
    added = load_bundle(reexport_bundle(indexed[0], tmp_path / "added", retrieval=RetrievalOptions(max_segments=8)))
    assert len(added.retrieval) == 8  # a bundle given an index from the tasks its provenance names
    adapted = adapt(again, [a_demo()], AdaptSettings(retrieve=2)).save(tmp_path / "adapted")
    assert "retrieval" not in load_bundle(adapted).spec and not (adapted / "retrieval.safetensors").exists()

    lost = tmp_path / "lost"
    shutil.copytree(indexed[1], lost)
    (lost / "retrieval.safetensors").unlink()
    with pytest.raises(BundleError, match="come together or not at all"):
        load_bundle(lost)
    other = tmp_path / "other"
    shutil.copytree(indexed[1], other)
    shutil.copy(tmp_path / "added" / "retrieval.safetensors", other / "retrieval.safetensors")
    assert load_bundle(other).digest != bundle_digest(indexed[1])  # the digest covers the index
    (other / "retrieval.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(BundleError, match="not this bundle's retrieval index"):
        load_bundle(other)


@pytest.mark.server
def test_the_server_retrieves_and_keeps_the_index_with_its_copy_of_the_bundle(indexed, tmp_path) -> None:
    """A real server serving the indexed bundle adapts with retrieve, and keeps the index in its own copy of the
    bundle; an indexed bundle loaded as a tar through the model repository retrieves too."""
    import io
    import tarfile

    from server_harness import ServerProcess, post

    source = tmp_path / "bundle"
    shutil.copytree(indexed[1], source)
    state = tmp_path / "state"
    srv = ServerProcess([f"indexed={source}", f"plain={indexed[0]}"], state).wait_ready()
    try:
        reply = srv.client.adapt("arm", [a_demo()], model="indexed", settings={"retrieve": 3})
        assert reply["report"]["retrieved"]["segments"] == 3
        refused = post(srv, "/adapt", json.dumps({"robot_id": "other", "model": "plain", "demonstrations": [
            {"observations": a_demo().observations.tolist(), "actions": a_demo().actions.tolist()}],
            "settings": {"retrieve": 3}}).encode(), "application/json")  # fmt: skip
        assert (refused[0], refused[1]["error"]) == (422, "retrieval_unavailable"), refused
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w") as tar:
            for f in sorted(source.iterdir()):
                tar.add(f, arcname=f"indexed/{f.name}")
        status, body = post(srv, "/v2/repository/models/uploaded/load", buf.getvalue(), "application/x-tar")
        assert status == 200, body
        again = srv.client.adapt("arm2", [a_demo()], model="uploaded", settings={"retrieve": 2})
        assert again["report"]["retrieved"]["segments"] == 2
    finally:
        srv.stop()
    kept = [d for d in (state / "bundles").iterdir() if not d.name.startswith(".")]
    assert ["hierarchy.onnx", "retrieval.safetensors", "spec.json", "weights.safetensors"] in [
        sorted(p.name for p in d.iterdir()) for d in kept
    ]
