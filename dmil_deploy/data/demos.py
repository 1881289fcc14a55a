"""Demonstrations in memory, normalisation statistics, and the batch sampler of meta-training (its batches are
`algo.batch.Batch`). Importing it needs only numpy; torch is loaded when a batch is built."""

from __future__ import annotations

from dataclasses import InitVar, dataclass, field
from typing import Protocol

import numpy as np

from dmil_deploy.algo.batch import Batch, TaskBatches
from dmil_deploy.settings import InputError


class InnerGenerator(Protocol):
    """Demonstrations generated from one (observations, actions) with a seed: meta-training's inner batches draw
    from them too (the trainer makes it from deploy/generate.py)."""

    def __call__(self, obs: np.ndarray, actions: np.ndarray, seed: int) -> list[tuple[np.ndarray, np.ndarray]]: ...


class ObjectRandomizer(Protocol):
    """What the sampler asks of a randomisation of untouched objects (data/untouched.py's UntouchedObjects)."""

    def untouched(self, obs: np.ndarray) -> np.ndarray: ...

    def randomize(self, obs: np.ndarray, untouched: np.ndarray, rng: np.random.Generator) -> np.ndarray: ...


@dataclass
class Demo:
    """One demonstration: observations [T, obs_dim] and actions [T, act_dim] (float32), plus optional extras."""

    observations: np.ndarray
    actions: np.ndarray
    info: dict = field(default_factory=dict)
    where: InitVar[str] = "a demonstration"  # how errors name it

    def __post_init__(self, where: str) -> None:
        """The one structural check of a demonstration (InputError, a ValueError, with a machine-readable code)."""
        o = self.observations = np.asarray(self.observations, dtype=np.float32)
        a = self.actions = np.asarray(self.actions, dtype=np.float32)
        if o.ndim != 2 or a.ndim != 2:
            if o.size == 0 or a.size == 0:
                raise InputError("empty", f"{where} has no steps")
            raise InputError(
                "bad_shape", f"{where}: observations and actions must be 2-D (T, dim); got {o.shape} and {a.shape}"
            )
        if len(o) != len(a):
            raise InputError("bad_shape", f"{where}: {len(o)} observations but {len(a)} actions")

    def __len__(self) -> int:
        return len(self.observations)


@dataclass
class Normalizer:
    """Per-dimension mean/std of observations and actions; the networks see normalised values.

    `features` (optional, [F, obs_dim] of 0 and +-1): differences of observation slots the networks also see, e.g.
    object - hand, computed from the raw observation and normalised by their own mean/std (`feat_mean`, `feat_std`)
    and appended after the normalised observation. They are linear in the observation, so the serving graph folds
    them into its first layer as it folds the normalisation (deploy/graph.py); the robot sends the observation as
    it is."""

    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_mean: np.ndarray
    act_std: np.ndarray
    features: np.ndarray | None = None
    feat_mean: np.ndarray | None = None
    feat_std: np.ndarray | None = None
    # The observation dimensions of a future state the networks are conditioned on (data/future.py), appended
    # to the observation as the networks' input [observation, condition] and normalised with those dimensions'
    # own statistics; None: no condition.
    condition: np.ndarray | None = None

    @classmethod
    def fit(
        cls,
        demos: list[Demo],
        min_std: float = 1e-3,
        min_obs_std: np.ndarray | None = None,
        features: np.ndarray | None = None,
    ) -> Normalizer:
        """min_obs_std: the observations' least std per dimension (an embodiment's floor), else `min_std`; a
        feature's least std is the sum of its terms' (a difference of two floored slots moves at least as much)."""
        obs = np.concatenate([d.observations for d in demos]).astype(np.float64)
        act = np.concatenate([d.actions for d in demos]).astype(np.float64)
        as32 = lambda a: np.asarray(a, dtype=np.float32)  # noqa: E731
        least = np.full(obs.shape[1], min_std) if min_obs_std is None else np.asarray(min_obs_std, np.float64)
        out = cls(
            as32(obs.mean(0)),
            as32(np.maximum(obs.std(0), min_std if min_obs_std is None else min_obs_std)),
            as32(act.mean(0)),
            as32(np.maximum(act.std(0), min_std)),
        )
        if features is not None and len(features):
            a = np.asarray(features, np.float64)
            f = obs @ a.T
            out.features, out.feat_mean = as32(a), as32(f.mean(0))
            out.feat_std = as32(np.maximum(f.std(0), np.abs(a) @ least))
        return out

    @property
    def in_dim(self) -> int:
        """What the networks' first layers take: the observation, the features after it, then the condition."""
        n_feat = 0 if self.features is None else len(self.features)
        return len(self.obs_mean) + n_feat + (0 if self.condition is None else len(self.condition))

    @property
    def input_dim(self) -> int:
        """What the serving graph takes: the raw observation, and the raw condition after it."""
        return len(self.obs_mean) + (0 if self.condition is None else len(self.condition))

    def norm_obs(self, obs: np.ndarray) -> np.ndarray:
        """The networks' input from the raw one: an observation, or [observation, condition] when conditioned."""
        obs = np.asarray(obs)
        n = len(self.obs_mean)
        x, cond = (obs, None) if self.condition is None else (obs[..., :n], obs[..., n:])
        parts = [((x - self.obs_mean) / self.obs_std).astype(np.float32)]
        if self.features is not None:
            f = (np.asarray(x, np.float32) @ self.features.T - self.feat_mean) / self.feat_std
            parts.append(f.astype(np.float32))
        if cond is not None:
            parts.append(((cond - self.obs_mean[self.condition]) / self.obs_std[self.condition]).astype(np.float32))
        return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=-1)

    def obs_affine(self) -> tuple[np.ndarray, np.ndarray]:
        """norm_obs as an affine map, float64: norm_obs(x) = P @ x + q, P [in_dim, input_dim] (what the serving
        graph folds into its first layers)."""
        inv_std = 1.0 / self.obs_std.astype(np.float64)
        p, q = np.diag(inv_std), -self.obs_mean.astype(np.float64) * inv_std
        if self.features is not None:
            inv_feat = 1.0 / self.feat_std.astype(np.float64)
            p = np.vstack([p, self.features.astype(np.float64) * inv_feat[:, None]])
            q = np.concatenate([q, -self.feat_mean.astype(np.float64) * inv_feat])
        if self.condition is not None:  # the condition's columns after the observation's, its rows after the rest
            n, c = len(self.obs_mean), len(self.condition)
            rows = np.zeros((c, n + c))
            rows[np.arange(c), n + np.arange(c)] = inv_std[self.condition]
            p = np.vstack([np.hstack([p, np.zeros((len(p), c))]), rows])
            q = np.concatenate([q, -self.obs_mean.astype(np.float64)[self.condition] * inv_std[self.condition]])
        return p, q

    def norm_act(self, act: np.ndarray) -> np.ndarray:
        return ((act - self.act_mean) / self.act_std).astype(np.float32)

    def denorm_act(self, act: np.ndarray) -> np.ndarray:
        return (act * self.act_std + self.act_mean).astype(np.float32)

    def to_dict(self) -> dict[str, list]:
        keys = ("obs_mean", "obs_std", "act_mean", "act_std")
        keys += () if self.features is None else ("features", "feat_mean", "feat_std")
        out = {k: getattr(self, k).tolist() for k in keys}
        return out | ({} if self.condition is None else {"condition": [int(i) for i in self.condition]})

    @classmethod
    def from_dict(cls, data: dict[str, list]) -> Normalizer:
        keys = ("obs_mean", "obs_std", "act_mean", "act_std")
        keys += ("features", "feat_mean", "feat_std") if data.get("features") else ()
        out = cls(*(np.asarray(data[k], dtype=np.float32) for k in keys))
        if data.get("condition") is not None:
            out.condition = np.asarray(data["condition"], dtype=np.int64)
        return out


def demos_to_batch(demos: list[Demo], norm: Normalizer, window: int | None = None) -> Batch:
    """Whole demonstrations as one padded batch (used for adaptation and evaluation); their observations are the
    networks' raw input (with the condition appended, for a conditioned normaliser: data/future.py)."""
    length = window or max(len(d) for d in demos)
    segments = [(norm.norm_obs(d.observations[:length]), norm.norm_act(d.actions[:length])) for d in demos]
    return _pad(segments, length, segments[0][0].shape[1], demos[0].actions.shape[1])


def _pad(segments: list[tuple[np.ndarray, np.ndarray]], length: int, obs_dim: int, act_dim: int) -> Batch:
    import torch

    obs = np.zeros((len(segments), length, obs_dim), np.float32)
    act = np.zeros((len(segments), length, act_dim), np.float32)
    mask = np.zeros((len(segments), length), np.float32)
    for i, (o, a) in enumerate(segments):
        obs[i, : len(o)], act[i, : len(a)], mask[i, : len(o)] = o, a, 1.0
    return Batch(torch.from_numpy(obs), torch.from_numpy(act), torch.from_numpy(mask))


class TaskSampler:
    """Samples the meta-batches of Algorithm 1: m tasks, and for each four batches tau1..tau4 of segments.

    Demonstrations are normalised once up front. Segments are `window` steps from a random start (shorter
    demonstrations are padded and masked). All randomness comes from one numpy Generator whose state is
    JSON-serialisable, so a resumed run draws exactly the batches the interrupted one would have drawn.
    """

    def __init__(
        self,
        tasks: dict[str, list[Demo]],
        norm: Normalizer,
        seed: int = 0,
        untouched: ObjectRandomizer | None = None,
        inner_generate: InnerGenerator | None = None,
    ) -> None:
        """untouched: each segment's readings of the objects its demonstration does not move are randomised
        (data/untouched.py); the demonstrations are then kept as they are and normalised segment by segment.
        inner_generate: with inner_demos, tau1 and tau2 also draw from demonstrations generated from theirs."""
        if not tasks:
            raise ValueError("no tasks to train on")
        empty = [name for name, demos in tasks.items() if not demos]
        if empty:
            raise ValueError(f"tasks without demonstrations: {empty}")
        self.names = sorted(tasks)
        self.norm = norm
        self.untouched, self.inner_generate = untouched, inner_generate
        self._raw = {n: [(d.observations, d.actions) for d in tasks[n]] for n in self.names} if inner_generate else {}
        keep = (lambda obs: obs) if untouched else norm.norm_obs
        self._data = {n: [(keep(d.observations), norm.norm_act(d.actions)) for d in tasks[n]] for n in self.names}
        still = untouched.untouched if untouched else lambda obs: None
        self._still = {n: [still(d.observations) for d in tasks[n]] for n in self.names}  # objects it leaves at rest
        first = self._data[self.names[0]][0]
        self.obs_dim, self.act_dim = norm.in_dim, first[1].shape[1]
        self.rng = np.random.default_rng(seed)

    def segments(
        self, task: str, count: int, window: int, among: np.ndarray | None = None, extra: list | None = None
    ) -> Batch:
        """`count` windows, each from a random demonstration of the task (of those at indices `among`, if given;
        and of `extra`, normalised (observations, actions) pairs, if given)."""
        demos = self._data[task]
        if among is None:
            picks = self.rng.integers(len(demos), size=count)
        elif extra:
            demos = [*(demos[i] for i in among), *extra]
            picks = self.rng.integers(len(demos), size=count)
        else:
            picks = among[self.rng.integers(len(among), size=count)]
        starts = [int(self.rng.integers(max(1, len(demos[j][0]) - window + 1))) for j in picks]
        out = [(demos[j][0][s : s + window], demos[j][1][s : s + window]) for j, s in zip(picks, starts, strict=True)]
        if self.untouched:  # drawn after the windows, which are then those a plain sampler would draw
            still, rand = self._still[task], self.untouched.randomize
            out = [(self.norm.norm_obs(rand(o, still[j], self.rng)), a) for (o, a), j in zip(out, picks, strict=True)]
        return _pad(out, window, self.obs_dim, self.act_dim)

    def meta_batch(self, num_tasks: int, trajs: int, window: int, inner_demos: int = 0) -> list[TaskBatches]:
        """m tasks' tau1..tau4. inner_demos = 0: each batch from any of the task's demonstrations; k > 0: tau1 and
        tau2 (the inner loop) from k of them, as the test adapts on k, and tau3 and tau4 from its other ones, so
        the meta-learner is asked what the test asks: to generalise from k demonstrations to new ones."""
        replace = num_tasks > len(self.names)
        chosen = self.rng.choice(len(self.names), size=num_tasks, replace=replace)
        if not inner_demos:
            return [TaskBatches(*(self.segments(self.names[i], trajs, window) for _ in range(4))) for i in chosen]
        return [self._support_and_query(self.names[i], trajs, window, inner_demos) for i in chosen]

    def _support_and_query(self, task: str, trajs: int, window: int, k: int) -> TaskBatches:
        n = len(self._data[task])
        if n <= k:
            raise ValueError(f"task {task!r} has {n} demonstrations; inner_demos={k} needs at least {k + 1}")
        order = self.rng.permutation(n)
        inner, outer = order[:k], order[k:]
        made = self._generated(task, inner) if self.inner_generate else None
        return TaskBatches(
            *(self.segments(task, trajs, window, part, made if part is inner else None)
              for part in (inner, inner, outer, outer))
        )  # fmt: skip

    def _generated(self, task: str, inner: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Demonstrations generated from each of the inner ones, normalised (their targets from this sampler's
        generator, so a resumed run generates what the interrupted one would have)."""
        seed = int(self.rng.integers(2**31))
        made = [pair for i, j in enumerate(inner) for pair in self.inner_generate(*self._raw[task][j], seed + i)]
        return [(self.norm.norm_obs(obs), self.norm.norm_act(act)) for obs, act in made]

    def get_state(self) -> dict:
        return self.rng.bit_generator.state

    def set_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state
