"""The checkpoint format: a directory holding

    checkpoint.json       format version, training config, dims, bounds, normalisation, control rate, progress
    weights.safetensors   the hierarchy's parameters (high.* and skills.*)
    optimizer.safetensors Adam's moment tensors (only needed to resume training)

No pickle anywhere: tensors in safetensors, everything else JSON.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from dmil_deploy.algo.config import TrainConfig
from dmil_deploy.algo.networks import Hierarchy
from dmil_deploy.data.demos import Normalizer
from dmil_deploy.files import atomic_write

FORMAT = "dmil-checkpoint/1"


@dataclass
class Checkpoint:
    config: TrainConfig
    obs_dim: int
    act_dim: int
    normalizer: Normalizer
    obs_low: list[float]
    obs_high: list[float]
    act_low: list[float]
    act_high: list[float]
    control_rate_hz: float
    state_dict: dict[str, torch.Tensor]
    step: int = 0
    tasks: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)  # provenance, sampler state, ...

    def build_model(self) -> Hierarchy:
        model = make_model(self.config, self.normalizer.in_dim, self.act_dim)
        model.load_state_dict(self.state_dict)
        return model


def make_model(cfg: TrainConfig, in_dim: int, act_dim: int) -> Hierarchy:
    """in_dim: the normalised observation and its features (Normalizer.in_dim)."""
    return Hierarchy(in_dim, act_dim, cfg.num_skills, cfg.hidden_sizes, cfg.hidden_sizes)


def save_checkpoint(ckpt: Checkpoint, directory: str | Path, optimizer: torch.optim.Optimizer | None = None) -> Path:
    """Write atomically (temp file, fsync, rename), weights before the JSON that refers to them."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in ckpt.state_dict.items()}
    atomic_write(d / "weights.safetensors", lambda p: save_file(tensors, str(p)))
    meta = {
        "format": FORMAT,
        "config": ckpt.config.to_dict(),
        "obs_dim": ckpt.obs_dim,
        "act_dim": ckpt.act_dim,
        "normalization": ckpt.normalizer.to_dict(),
        "obs_bounds": {"low": ckpt.obs_low, "high": ckpt.obs_high},
        "act_bounds": {"low": ckpt.act_low, "high": ckpt.act_high},
        "control_rate_hz": ckpt.control_rate_hz,
        "step": ckpt.step,
        "tasks": ckpt.tasks,
        "extra": ckpt.extra,
    }
    if optimizer is not None:
        opt_tensors, opt_meta = _optimizer_to_flat(optimizer)
        atomic_write(d / "optimizer.safetensors", lambda p: save_file(opt_tensors, str(p)))
        meta["optimizer"] = opt_meta
    atomic_write(d / "checkpoint.json", lambda p: p.write_text(json.dumps(meta, indent=1)))
    return d


def load_checkpoint(directory: str | Path) -> Checkpoint:
    d = Path(directory)
    meta_path, weights_path = d / "checkpoint.json", d / "weights.safetensors"
    for p in (meta_path, weights_path):
        if not p.is_file():
            raise FileNotFoundError(f"not a DMIL checkpoint: {p} is missing")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{meta_path}: unknown checkpoint format {meta.get('format')!r} (expected {FORMAT!r})")
    cfg = TrainConfig.from_dict(meta["config"])
    state = load_file(str(weights_path))
    ckpt = Checkpoint(
        config=cfg,
        obs_dim=int(meta["obs_dim"]),
        act_dim=int(meta["act_dim"]),
        normalizer=Normalizer.from_dict(meta["normalization"]),
        obs_low=meta["obs_bounds"]["low"],
        obs_high=meta["obs_bounds"]["high"],
        act_low=meta["act_bounds"]["low"],
        act_high=meta["act_bounds"]["high"],
        control_rate_hz=float(meta["control_rate_hz"]),
        state_dict=state,
        step=int(meta.get("step", 0)),
        tasks=list(meta.get("tasks", [])),
        extra=dict(meta.get("extra", {})),
    )
    expected = make_model(cfg, ckpt.normalizer.in_dim, ckpt.act_dim).state_dict()
    if set(expected) != set(state) or any(expected[k].shape != state[k].shape for k in expected):
        raise ValueError(f"{weights_path}: tensors do not match the architecture in {meta_path}")
    if not all(bool(torch.isfinite(t).all()) for t in state.values()):
        raise ValueError(f"{weights_path}: weights contain NaN or inf")
    return ckpt


def load_optimizer_state(directory: str | Path, optimizer: torch.optim.Optimizer) -> bool:
    d = Path(directory)
    meta = json.loads((d / "checkpoint.json").read_text())
    if "optimizer" not in meta or not (d / "optimizer.safetensors").is_file():
        return False
    _optimizer_from_flat(optimizer, load_file(str(d / "optimizer.safetensors")), meta["optimizer"])
    return True


def _optimizer_to_flat(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for key, value in st.items():
            if torch.is_tensor(value) and value.dim() > 0:
                tensors[f"{pid}.{key}"] = value.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{key}"] = float(value)
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _optimizer_from_flat(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        pid, key = name.split(".", 1)
        state.setdefault(int(pid), {})[key] = value
    for name, value in meta["scalars"].items():
        pid, key = name.split(".", 1)
        state.setdefault(int(pid), {})[key] = torch.tensor(value)
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def bounds_from_data(arrays: list[np.ndarray]) -> tuple[list[float], list[float]]:
    stacked = np.concatenate(arrays)
    return stacked.min(0).astype(float).tolist(), stacked.max(0).astype(float).tolist()
