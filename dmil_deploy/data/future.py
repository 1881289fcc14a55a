"""Future-state conditioning (`dmil train --future-horizon H`), FIST's idea in DMIL's two levels.

Both levels take, beside the observation, a condition: some dimensions of a state H steps ahead. In training (and
in adaptation, on the demonstrations adapted on) it is the demonstration's own state H steps later (its last
state near the end). While acting, the policy keeps the demonstrations it was adapted on and looks the condition
up on every step: the demonstration state nearest to the current one (L2 over the condition's dimensions, each
divided by its training std), searched in a window of `window` steps from the last index used and never going
back past it, then the state H steps after it. Of several demonstrations, the condition comes from one: by default
(`select="step"`) the one whose state is nearest at this step; with `select="episode"` the one whose states have been
nearest over the episode so far (the sum of its distances), so that the condition does not jump between demonstrations
that reached a state at different times. So a policy whose observation says nothing of the task (the
Kitchen: the same start for every order) is told at every step where its demonstration went next.

The networks' input is [observation, condition] (`Normalizer.condition` names the condition's dimensions); the
serving graph takes it raw, as one vector (docs/bundle.md#future-state-conditioning).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from dmil_deploy.data.demos import Demo
from dmil_deploy.settings import DEFAULT_LOOKUP, LOOKUP_SELECT

LOOKUP_WINDOW = 20  # steps ahead of the last index used that the lookup searches


def own_future(obs: np.ndarray, horizon: int, dims: np.ndarray) -> np.ndarray:
    """[T, len(dims)]: each step's state `horizon` steps later (the last state for the final steps)."""
    later = np.minimum(np.arange(len(obs)) + horizon, len(obs) - 1)
    return np.asarray(obs)[later][:, dims]


def conditioned(demos: Sequence[Demo], horizon: int, dims: np.ndarray) -> list[Demo]:
    """The demonstrations with their own future appended to each observation: the networks' raw input."""
    return [
        Demo(np.hstack([d.observations, own_future(d.observations, horizon, dims)]), d.actions, d.info) for d in demos
    ]


def nearest_ahead(states: np.ndarray, here: np.ndarray, start: int, window: int) -> tuple[int, float]:
    """The index of the state of `states` nearest to `here` among the `window` from `start`, and its distance."""
    span = states[start : start + window]
    dist = np.linalg.norm(span - here, axis=1)
    i = int(np.argmin(dist))
    return start + i, float(dist[i])


@dataclass
class FutureLookup:
    """The condition while acting, from the demonstrations adapted on: per demonstration its states (the
    condition's dimensions `dims` of its observations, raw) and the index last used; `scale` (the dimensions'
    training std) divides each dimension for the distance; `select` (LOOKUP_SELECT) which demonstration the
    condition comes from."""

    states: list[np.ndarray]
    dims: np.ndarray
    horizon: int
    scale: np.ndarray
    window: int = LOOKUP_WINDOW
    select: str = DEFAULT_LOOKUP
    last: list[int] = field(default_factory=list)
    travelled: np.ndarray = field(default_factory=lambda: np.zeros(0))  # per demonstration, its distances summed

    def __post_init__(self) -> None:
        if self.select not in LOOKUP_SELECT:
            raise ValueError(f"the lookup's select must be one of {sorted(LOOKUP_SELECT)} (got {self.select!r})")
        self._scaled = [s / self.scale for s in self.states]
        self.reset()

    def reset(self) -> None:
        """A new episode: every demonstration is searched from its start again."""
        self.last = [0] * len(self.states)
        self.travelled = np.zeros(len(self.states))

    def condition(self, obs: np.ndarray) -> np.ndarray:
        """The condition for this observation; each demonstration's index moves on to its nearest state."""
        here = np.asarray(obs, np.float32)[self.dims] / self.scale
        dist = np.empty(len(self.states))
        for d, scaled in enumerate(self._scaled):
            self.last[d], dist[d] = nearest_ahead(scaled, here, self.last[d], self.window)
        self.travelled += dist
        d = int(np.argmin(dist if self.select == "step" else self.travelled))  # ties: the first
        states = self.states[d]
        return states[min(self.last[d] + self.horizon, len(states) - 1)]

    def to_dict(self) -> dict:
        """What a bundle of the adapted policy records, so that it acts the same when loaded (spec.json)."""
        return {"states": [s.tolist() for s in self.states], "window": self.window, "select": self.select}
