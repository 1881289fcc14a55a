"""Checkpoint -> bundle: `dmil export CHECKPOINT` and the in-memory bundle that `dmil evaluate` adapts."""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any

from dmil_deploy.algo.dmil import LevelParams
from dmil_deploy.algo.networks import Hierarchy
from dmil_deploy.deploy.bundle import Bundle, BundleError, build_spec, bundle_from_parts, code_version, write_bundle
from dmil_deploy.embodiments import EMBODIMENTS, generic, parse_key
from dmil_deploy.envs.registry import EMBODIMENT_OF
from dmil_deploy.train.checkpoint import load_checkpoint


def spec_from_checkpoint(
    checkpoint: str | Path, name: str, embodiment: str | None = None, gripper_channels: tuple[int, ...] = ()
) -> tuple[dict[str, Any], Hierarchy]:
    """The bundle spec for a checkpoint, and its hierarchy."""
    ckpt = load_checkpoint(checkpoint)
    if embodiment:
        name, version = parse_key(embodiment)
        if name not in EMBODIMENTS or version != EMBODIMENTS[name].version:
            known = sorted(e.key for e in EMBODIMENTS.values())
            raise BundleError(f"unknown embodiment {embodiment!r}; known: {known} (or leave it out)")
        emb = EMBODIMENTS[name]
    else:
        known = EMBODIMENT_OF.get(ckpt.extra.get("env") or ckpt.extra.get("suite", ""))
        emb = EMBODIMENTS[known] if known else generic(ckpt.obs_dim, ckpt.act_dim, gripper_channels)
    collected_for = ckpt.extra.get("embodiment")
    if collected_for and collected_for != emb.key and emb.name != "generic":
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


def bundle_from_checkpoint(checkpoint: str | Path, name: str | None = None) -> Bundle:
    """A checkpoint as an in-memory bundle (what `dmil evaluate` adapts and acts with)."""
    spec, model = spec_from_checkpoint(checkpoint, name or Path(checkpoint).name)
    return bundle_from_parts(spec, LevelParams(*model.split_params()).flat())


def export_checkpoint(
    checkpoint: str | Path,
    out: str | Path,
    name: str | None = None,
    embodiment: str | None = None,
    gripper_channels: tuple[int, ...] = (),
) -> Path:
    """`dmil export`: a checkpoint's meta-trained hierarchy as a bundle."""
    spec, model = spec_from_checkpoint(checkpoint, name or Path(out).name, embodiment, gripper_channels)
    return write_bundle(out, spec, model, LevelParams(*model.split_params()))
