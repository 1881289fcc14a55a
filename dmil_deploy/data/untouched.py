"""Objects the policy learns to ignore (`dmil train --randomize-untouched`).

A policy trained only on demonstrations where an object sits still treats any change of that object's readings as
a new situation: once a new task moves it, every later action is taken from states no training demonstration had.
So in meta-training, every segment drawn replaces the readings of each scene object its demonstration does not
touch with one reading, held for the whole segment (an object at rest stays where it is): a reading that object
takes elsewhere in the data (any step of any training demonstration that moves it), or, for an object no
demonstration moves, a draw from its declared physical range (the embodiment's `objects`). The actions stay as
they were, so the networks learn that those readings do not bear on them. Velocities are left as recorded (an
object at rest has none, wherever it rests).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from dmil_deploy.data.demos import Demo
from dmil_deploy.embodiments import Embodiment

# An object moves in a demonstration when one of its readings travels more than this part of its declared range:
# far above the jitter of an object at rest, far below any sub-task's motion.
MOVE_FRACTION = 0.05


@dataclass
class UntouchedObjects:
    """Per scene object: its observation dimensions, range, and the readings it takes where it moves (None: no
    demonstration moves it, so draws come from the range)."""

    names: list[str]
    dims: list[np.ndarray]
    low: list[np.ndarray]
    high: list[np.ndarray]
    pools: list[np.ndarray | None]
    # per object, [dimension of `dims`, column] pairs of a future state appended to the observation (data/future.py;
    # `with_condition`): the held reading is the object's future reading too
    copies: list[np.ndarray] = field(default_factory=list)

    @classmethod
    def fit(cls, emb: Embodiment, demos: Sequence[Demo]) -> UntouchedObjects:
        if not emb.scene_objects:
            raise ValueError(
                f"randomising untouched objects needs the scene's objects: embodiment {emb.key} declares none (give "
                "the object slot an 'objects' list: docs/embodiments.md#scene-objects)"
            )
        out = cls([], [], [], [], [])
        for obj in emb.scene_objects:
            out.names.append(obj.name)
            out.dims.append(emb.object_dims(obj))
            out.low.append(np.asarray(obj.low, np.float64))
            out.high.append(np.asarray(obj.high, np.float64))
        moved = [out.moved(d.observations) for d in demos]
        for i, dims in enumerate(out.dims):
            movers = [d.observations[:, dims] for d, m in zip(demos, moved, strict=True) if m[i]]
            out.pools.append(np.concatenate(movers) if movers else None)
        return out

    def with_condition(self, condition: np.ndarray, obs_dim: int) -> UntouchedObjects:
        """For observations with the state of dimensions `condition` appended (`--future-horizon`): an untouched
        object's one reading then stands in its appended future dimensions as well. Returns self."""
        column = {int(d): obs_dim + j for j, d in enumerate(condition)}
        self.copies = [
            np.array([(k, column[int(d)]) for k, d in enumerate(dims) if int(d) in column], np.int64).reshape(-1, 2)
            for dims in self.dims
        ]
        return self

    def moved(self, obs: np.ndarray) -> np.ndarray:
        """Per object, whether the demonstration with these observations moves it."""
        travel = [np.ptp(obs[:, dims], axis=0) for dims in self.dims]
        return np.array(
            [np.any(t > MOVE_FRACTION * (hi - lo)) for t, lo, hi in zip(travel, self.low, self.high, strict=True)]
        )

    def untouched(self, obs: np.ndarray) -> np.ndarray:
        """The indices of the objects a demonstration does not move."""
        return np.flatnonzero(~self.moved(obs))

    def randomize(self, obs: np.ndarray, untouched: Sequence[int], rng: np.random.Generator) -> np.ndarray:
        """A copy of `obs` with each untouched object's readings set to one draw, the same at every step."""
        out = np.array(obs, dtype=np.float32, copy=True)
        for i in untouched:
            pool = self.pools[i]
            reading = pool[rng.integers(len(pool))] if pool is not None else rng.uniform(self.low[i], self.high[i])
            out[:, self.dims[i]] = reading
            if self.copies:
                out[:, self.copies[i][:, 1]] = reading[self.copies[i][:, 0]]
        return out

    def randomized_copies(self, demos: Sequence[Demo], seed: int) -> list[Demo]:
        """Each demonstration once randomised (a generator of its own, so the sampler's draws stay as they are): what
        the normaliser and the observation limits are fitted on beside the demonstrations, so that both span what
        training shows the networks."""
        rng = np.random.default_rng(seed)
        return [Demo(self.randomize(d.observations, self.untouched(d.observations), rng), d.actions) for d in demos]

    def widen(self, low: list[float], high: list[float]) -> tuple[list[float], list[float]]:
        """Observation bounds that also span the declared range of each object drawn from it."""
        low, high = list(low), list(high)
        for i in (i for i, pool in enumerate(self.pools) if pool is None):
            for d, lo, hi in zip(self.dims[i], self.low[i], self.high[i], strict=True):
                low[d], high[d] = min(low[d], float(lo)), max(high[d], float(hi))
        return low, high

    def describe(self) -> dict[str, str]:
        """What each object's draws come from, for the checkpoint's record."""
        return {name: "declared range" if pool is None else "data" for name, pool in zip(self.names, self.pools,
                                                                                          strict=True)}  # fmt: skip
