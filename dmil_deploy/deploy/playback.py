"""What a demonstration does with no learning at all: the bar any policy adapted on it must clear.

- `ReplayPolicy`: the demonstration's actions, open loop, step by step (the hold action, zero, after its end).
- `LookupPolicy`: the action of the demonstration state nearest to the current one (plain L2 over the chosen
  observation dimensions), searched in a window of `window` steps from the last index used and never going back
  (what REGENT calls Retrieve-and-Play; FIST's test-time lookup without its learned distance). With several
  demonstrations each keeps its own index and the nearest state of any of them is taken.

Both implement `policy_interface.Policy`; `dmil evaluate --playback replay|lookup` rolls them out where the adapted
hierarchy would be, on the same demonstrations and episodes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dmil_deploy.data.future import LOOKUP_WINDOW, nearest_ahead

PLAYBACK = ("replay", "lookup")


@dataclass
class ReplayPolicy:
    actions: np.ndarray  # [T, act_dim] of the demonstration played back
    t: int = 0

    def reset(self) -> None:
        self.t = 0

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, int]:
        step, self.t = self.t, self.t + 1
        if step >= len(self.actions):
            return np.zeros(self.actions.shape[1], np.float32), -1  # the demonstration is over: zero motion
        return self.actions[step].astype(np.float32), 0


@dataclass
class LookupPolicy:
    states: list[np.ndarray]  # per demonstration, [T, len(dims)]: the states searched
    actions: list[np.ndarray]  # per demonstration, [T, act_dim]
    dims: np.ndarray  # the observation dimensions compared
    window: int = LOOKUP_WINDOW
    last: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.last = [0] * len(self.states)

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, int]:
        here = np.asarray(obs, np.float64)[self.dims]
        best = (np.inf, 0, 0)
        for d, states in enumerate(self.states):
            self.last[d], dist = nearest_ahead(states, here, self.last[d], self.window)  # never back past it
            best = min(best, (dist, d, self.last[d]))
        _, d, i = best
        return self.actions[d][i].astype(np.float32), d


def playback_policy(method: str, demos: list, dims: np.ndarray | None = None):
    """`method` ("replay": the first demonstration; "lookup": all of them) on `demos`; `dims`: the observation
    dimensions the lookup compares (None: all)."""
    if method == "replay":
        return ReplayPolicy(np.asarray(demos[0].actions))
    if method == "lookup":
        width = np.asarray(demos[0].observations).shape[1]
        dims = np.arange(width) if dims is None else np.asarray(dims)
        states = [np.asarray(d.observations, np.float64)[:, dims] for d in demos]
        return LookupPolicy(states, [np.asarray(d.actions) for d in demos], dims)
    raise ValueError(f"playback {method!r}: one of {PLAYBACK}")
