"""Checkpoint -> bundle: `dmil export CHECKPOINT` and the in-memory bundle that `dmil evaluate` adapts."""

from __future__ import annotations

import datetime as dt
import warnings
from pathlib import Path
from typing import Any

from dmil_deploy.algo.dmil import LevelParams
from dmil_deploy.algo.networks import Hierarchy
from dmil_deploy.deploy.bundle import (
    Bundle,
    BundleError,
    add_retrieval,
    build_spec,
    bundle_from_parts,
    code_version,
    write_bundle,
)
from dmil_deploy.deploy.retrieval import RetrievalOptions
from dmil_deploy.embodiments import EMBODIMENTS, Embodiment, generic, recorded_embodiment, resolve_embodiment
from dmil_deploy.envs.registry import EMBODIMENT_OF
from dmil_deploy.train.checkpoint import load_checkpoint


def spec_from_checkpoint(
    checkpoint: str | Path, name: str, embodiment: str | None = None, gripper_channels: tuple[int, ...] = ()
) -> tuple[dict[str, Any], Hierarchy]:
    """The bundle spec for a checkpoint, and its hierarchy."""
    ckpt = load_checkpoint(checkpoint)
    emb = embodiment_of_checkpoint(ckpt, embodiment, gripper_channels)
    collected_for = ckpt.extra.get("embodiment")
    if collected_for and collected_for != emb.key:
        raise BundleError(f"{checkpoint} was trained on data collected for {collected_for}, not {emb.key}")
    if emb.obs_dim != ckpt.obs_dim or len(emb.act_names) != ckpt.act_dim:
        raise BundleError(
            f"embodiment {emb.key} has obs/act dims {emb.obs_dim}/{len(emb.act_names)} but the checkpoint "
            f"{ckpt.obs_dim}/{ckpt.act_dim} (data collected with another version of its layout? collect it again)"
        )
    provenance = {
        "suite": ckpt.extra.get("suite"),
        "data": ckpt.extra.get("data"),
        "checkpoint": str(checkpoint),
        "checkpoint_step": ckpt.step,
        "tasks": ckpt.tasks,
        "code_version": code_version(),
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }
    spec = build_spec(
        name,
        ckpt.config,
        emb,
        ckpt.normalizer,
        (ckpt.obs_low, ckpt.obs_high),
        (ckpt.act_low, ckpt.act_high),
        ckpt.control_rate_hz,
        provenance,
    )
    return spec, ckpt.build_model()


def embodiment_of_checkpoint(ckpt, ref: str | None, gripper_channels: tuple[int, ...] = ()) -> Embodiment:
    """The embodiment a bundle is exported for: the one named (a file or a key), else the one the training data
    recorded, else its simulator's, else `generic` (one flat `state` slot: a warning says to describe the robot)."""
    if ref:
        return resolve_embodiment(ref)
    recorded = recorded_embodiment(ckpt.extra)
    if recorded is not None:
        return recorded
    known = EMBODIMENT_OF.get(ckpt.extra.get("env") or ckpt.extra.get("suite", ""))
    if known:
        return EMBODIMENTS[known]
    warnings.warn(
        "the training data names no embodiment: exporting for 'generic' (one flat 'state' slot, a zero hold action, "
        "the least std 1e-3 everywhere, so a channel that barely moved in training gets narrow observation limits). "
        "Describe the robot in an embodiment file (docs/embodiments.md) and give it with --embodiment FILE",
        stacklevel=2,
    )
    kinds = ckpt.extra.get("action_kinds")  # what `dmil import` recorded of the channels
    grippers = tuple(c for c, k in enumerate(kinds or ()) if k == "gripper")
    if kinds and gripper_channels and tuple(gripper_channels) != grippers:
        raise ValueError(f"--gripper-channels {list(gripper_channels)} disagrees with the data's action kinds {kinds}")
    readings = tuple(ckpt.extra.get("action_readings") or ())
    return generic(ckpt.obs_dim, ckpt.act_dim, gripper_channels, tuple(kinds or ()), readings)


def bundle_from_checkpoint(checkpoint: str | Path, name: str | None = None) -> Bundle:
    """A checkpoint as an in-memory bundle (what `dmil evaluate` adapts and acts with)."""
    spec, model = spec_from_checkpoint(checkpoint, name or Path(checkpoint).name)
    return bundle_from_parts(spec, LevelParams(*model.split_params()).flat())


def load_policy_source(path: str | Path) -> Bundle:
    """What `dmil evaluate` and `dmil heldout` adapt: a bundle directory (its spec's adaptation defaults apply), or a
    checkpoint's meta-trained hierarchy as an in-memory bundle."""
    from dmil_deploy.deploy.bundle import load_bundle

    return load_bundle(path) if (Path(path) / "spec.json").is_file() else bundle_from_checkpoint(path)


def export_checkpoint(
    checkpoint: str | Path,
    out: str | Path,
    name: str | None = None,
    embodiment: str | None = None,
    gripper_channels: tuple[int, ...] = (),
    retrieval: RetrievalOptions | None = None,
) -> Path:
    """`dmil export`: a checkpoint's meta-trained hierarchy as a bundle (with `retrieval`: and an index of its
    training data's segments, deploy/retrieval.py)."""
    spec, model = spec_from_checkpoint(checkpoint, name or Path(out).name, embodiment, gripper_channels)
    optional = {}
    if retrieval is not None:
        ckpt = load_checkpoint(checkpoint)
        add_retrieval(spec, optional, ckpt.tasks, retrieval.data or ckpt.extra.get("data"), ckpt.config.seed,
                      retrieval.max_segments)  # fmt: skip
    return write_bundle(out, spec, model, LevelParams(*model.split_params()), optional)

