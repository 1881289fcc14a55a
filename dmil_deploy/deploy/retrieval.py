"""Retrieval at adaptation (`settings.retrieve`): the idea of Behavior Retrieval (Du et al., RSS 2023), the
training data's segments nearest to the demonstration given join the adaptation batch, with a weight.

A bundle exported with an index (`dmil export --retrieval-index`) carries `retrieval.safetensors`: segments of
SEGMENT_STEPS consecutive steps (observations and actions, float16) cut from its training demonstrations, at most
`max_segments` of them drawn evenly at random. A segment's key is its normalised observation at its first, middle
and last step (computed when the bundle loads, with the bundle's normaliser). At adaptation, the posted
demonstration is cut into segments of the same length (half a segment apart) and keyed alike; the `count` index
segments nearest to any of them (L2 between keys) are added to the batch, each weighing `weight` against a real step's
1 in both levels' losses. No learned embedding: a key is the segment's states and actions themselves (Behavior
Retrieval embeds state-action pairs, so that what is retrieved is the same behaviour in the same place, not any
motion through the demonstration's states).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dmil_deploy.algo.batch import Batch
from dmil_deploy.data.demos import Demo, Normalizer

FILE = "retrieval.safetensors"
DEFAULT_WEIGHT = 0.5  # what a retrieved step weighs in the losses against a given one's 1
SEGMENT_STEPS = 20
MAX_SEGMENTS = 10_000  # about 17 MB for a Sawyer (39 observation, 4 action dimensions), in float16


@dataclass
class RetrievalIndex:
    obs: np.ndarray  # [N, SEGMENT_STEPS, obs_dim] raw observations
    act: np.ndarray  # [N, SEGMENT_STEPS, act_dim] raw actions
    keys: np.ndarray | None = None  # [N, 3 * (obs_dim + act_dim)]: `keyed` computes them with the bundle's normaliser

    def __len__(self) -> int:
        return len(self.obs)

    def keyed(self, norm: Normalizer) -> RetrievalIndex:
        self.keys = segment_keys(norm, self.obs.astype(np.float32), self.act.astype(np.float32))
        return self

    def nearest(self, norm: Normalizer, demo: Demo, count: int) -> tuple[list[Demo], np.ndarray]:
        """The `count` segments nearest to those of one demonstration (nearest first), and their distances."""
        stride = SEGMENT_STEPS // 2
        query = segment_keys(norm, *(cut(np.asarray(x, np.float32), stride) for x in (demo.observations, demo.actions)))
        # the squared distance of every index key to every query key, without an [N, Q, D] array
        sq = (self.keys**2).sum(1)[:, None] - 2.0 * self.keys @ query.T + (query**2).sum(1)[None, :]
        dist = np.sqrt(np.maximum(sq.min(1), 0.0))
        count = min(count, len(self))
        picks = np.argpartition(dist, count - 1)[:count]
        picks = picks[np.argsort(dist[picks], kind="stable")]
        demos = [Demo(self.obs[i].astype(np.float32), self.act[i].astype(np.float32), {"retrieved": int(i)})
                 for i in picks]  # fmt: skip
        return demos, dist[picks]

    def to_bytes(self) -> bytes:
        from safetensors.numpy import save

        return save({"obs": self.obs.astype(np.float16), "act": self.act.astype(np.float16)})


def cut(x: np.ndarray, stride: int) -> np.ndarray:
    """[S, SEGMENT_STEPS, D]: the segments of one demonstration's observations (or actions), `stride` steps apart (a
    demonstration shorter than a segment is one segment, its last step repeated)."""
    if len(x) < SEGMENT_STEPS:
        x = np.vstack([x, np.repeat(x[-1:], SEGMENT_STEPS - len(x), axis=0)])
    starts = range(0, len(x) - SEGMENT_STEPS + 1, stride)
    return np.stack([x[s : s + SEGMENT_STEPS] for s in starts])


def segment_keys(norm: Normalizer, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
    """[S, 3 * (obs_dim + act_dim)] float32: each segment's normalised observation and action at its first, middle
    and last step."""
    at = [0, SEGMENT_STEPS // 2, SEGMENT_STEPS - 1]
    states = (obs[:, at] - norm.obs_mean) / norm.obs_std
    actions = (act[:, at] - norm.act_mean) / norm.act_std
    return np.concatenate([states, actions], axis=-1).reshape(len(obs), -1).astype(np.float32)


def build_index(demos: list[Demo], max_segments: int = MAX_SEGMENTS, seed: int = 0) -> RetrievalIndex:
    """The non-overlapping segments of the demonstrations, at most `max_segments` of them drawn at random."""
    if max_segments < 1:
        raise ValueError(f"a retrieval index needs at least one segment (got max_segments={max_segments})")
    obs, act = [], []
    for d in demos:
        n = len(d) // SEGMENT_STEPS * SEGMENT_STEPS
        if n:
            obs.append(d.observations[:n].reshape(-1, SEGMENT_STEPS, d.observations.shape[1]))
            act.append(d.actions[:n].reshape(-1, SEGMENT_STEPS, d.actions.shape[1]))
    if not obs:
        raise ValueError(f"no demonstration has {SEGMENT_STEPS} steps: nothing to index")
    obs, act = np.concatenate(obs), np.concatenate(act)
    if len(obs) > max_segments:
        keep = np.sort(np.random.default_rng(seed).choice(len(obs), max_segments, replace=False))
        obs, act = obs[keep], act[keep]
    with np.errstate(over="ignore"):  # a value float16 cannot hold becomes inf: refused just below
        index = RetrievalIndex(obs.astype(np.float16), act.astype(np.float16))
    if not (np.isfinite(index.obs).all() and np.isfinite(index.act).all()):
        raise ValueError("the demonstrations hold values float16 cannot store (beyond 65504): no index")
    return index


@dataclass
class RetrievalOptions:
    """`dmil export --retrieval-index`: the data to index (None: the data the model trained on, as it recorded it)
    and the most segments to keep."""

    data: str | None = None
    max_segments: int = MAX_SEGMENTS


def retrieval_index(tasks: list[str], data: str | None, seed: int, max_segments: int) -> tuple[RetrievalIndex, dict]:
    """The index of these training tasks' demonstrations in `data` (only the tasks the model trained on: a
    validation or test task is never in it), and the spec's record of it."""
    from dmil_deploy.data.format import load_split

    if not data or not (Path(data) / "manifest.json").is_file():
        raise ValueError(f"--retrieval-index needs the training data: {data!r} is not a data directory "
                         "(give --retrieval-data)")  # fmt: skip
    demos = load_split(data, "train", list(tasks))
    index = build_index([d for task in demos.values() for d in task], max_segments, seed)
    record: dict[str, Any] = {"segments": len(index), "segment_steps": SEGMENT_STEPS, "data": str(data),
                              "tasks": len(demos)}  # fmt: skip
    return index, record


def load_index(path: str | Path, obs_dim: int, act_dim: int) -> RetrievalIndex:
    """A bundle's index; ValueError (with what is wrong) for a file that is not one of this bundle's shape."""
    from safetensors.numpy import load_file

    tensors = load_file(str(path))
    if set(tensors) != {"obs", "act"}:
        raise ValueError(f"{Path(path).name}: holds {sorted(tensors)}, not 'obs' and 'act'")
    obs, act = tensors["obs"], tensors["act"]
    if obs.ndim != 3 or obs.shape[1:] != (SEGMENT_STEPS, obs_dim) or act.shape != (len(obs), SEGMENT_STEPS, act_dim):
        raise ValueError(
            f"{Path(path).name}: segments must be [N, {SEGMENT_STEPS}, {obs_dim}] and [N, {SEGMENT_STEPS}, {act_dim}] "
            f"(got {list(obs.shape)} and {list(act.shape)})"
        )
    if not len(obs) or not (np.isfinite(obs).all() and np.isfinite(act).all()):
        raise ValueError(f"{Path(path).name}: no segments, or values that are not finite")
    return RetrievalIndex(obs, act)


def packed(segments: list[Demo], norm: Normalizer, length: int, weight: float) -> Batch:
    """Retrieved segments as batch rows of `length` steps, several to a row with one masked step between them (so
    that no step pairs with another segment's in the high level's continuity term), each step weighing `weight`:
    a few rows where one segment to a padded row would multiply adaptation's cost."""
    import torch

    per_row = max(1, (length + 1) // (SEGMENT_STEPS + 1))
    rows = -(-len(segments) // per_row)
    width = max(length, SEGMENT_STEPS)
    obs = np.zeros((rows, width, norm.in_dim), np.float32)
    act = np.zeros((rows, width, segments[0].actions.shape[1]), np.float32)
    mask = np.zeros((rows, width), np.float32)
    for n, seg in enumerate(segments):
        r, at = divmod(n, per_row)
        start = at * (SEGMENT_STEPS + 1)
        obs[r, start : start + SEGMENT_STEPS] = norm.norm_obs(seg.observations)
        act[r, start : start + SEGMENT_STEPS] = norm.norm_act(seg.actions)
        mask[r, start : start + SEGMENT_STEPS] = weight
    return Batch(torch.from_numpy(obs), torch.from_numpy(act), torch.from_numpy(mask))
