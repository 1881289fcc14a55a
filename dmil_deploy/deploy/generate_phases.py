"""The phases of one demonstration, read from its state (generate.py uses them): the hand travelling to the object,
the approach tied to the resting object, the object moving with the hand, the last part tied to the goal; and the
hand path's offset at every step for a new object and goal position. Pure numpy."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PhaseSettings:
    """moved: how far (m) an object must leave its start to count as moved (MimicGen's contact, here from state).
    near: the radius (m) around the contact point (the hand's there) and around the end (the moved object's final
    place) inside which the path is tied to the object or the goal as a rigid copy; outside it, the transit ramps
    between frames. ramp: "path" ramps by the hand's progress along its path, "time" linearly in steps (as a naive
    transform of the whole path does)."""

    moved: float = 0.01
    near: float = 0.1
    ramp: str = "path"

    def __post_init__(self) -> None:
        if self.ramp not in ("path", "time"):
            raise ValueError(f"ramp must be 'path' or 'time', not {self.ramp!r}")
        if not (self.moved > 0 and self.near >= 0):
            raise ValueError("moved must be above 0 and near at least 0")


@dataclass(frozen=True)
class Phases:
    """Step boundaries of one demonstration of T steps: [0, arrive) transit to the object, [arrive, contact) the
    approach copied in the resting object's frame, [contact, settle) the object moving with the hand (the offset
    ramping to the end frame's), [settle, T) tied to the end frame. `moved`: the object that moves (None: none does;
    then [0, arrive) ramps straight to the end frame). `end`: "goal", "object:n", or None (the path keeps the
    object's offset to the end: nothing says where it goes)."""

    steps: int
    moved: int | None
    arrive: int
    contact: int
    settle: int
    end: str | None

    def spans(self) -> dict[str, list[int]]:
        """Each non-empty phase's [start, stop) (what the adaptation report records)."""
        names = ("transit", "approach", "carry", "end")
        bounds = (0, self.arrive, self.contact, self.settle, self.steps)
        return {n: [a, b] for n, a, b in zip(names, bounds, bounds[1:], strict=False) if b > a}


STILL, STILL_STEPS = 1e-3, 3  # an object is at rest once it moves less than 1 mm a step for 3 steps


def rest_index(path: np.ndarray) -> int:
    """The first step at which an object is at rest: Meta-world's first observation can hold a stale position
    (dial-turn, lever-pull: the next one is elsewhere) and some objects settle onto the table for a few steps
    (sweep's cube), so an object's start is read where it first stays still (0 if it never does)."""
    still = np.linalg.norm(np.diff(path, axis=0), axis=1) < STILL
    runs = np.convolve(still, np.ones(STILL_STEPS), "valid") if len(still) >= STILL_STEPS else np.zeros(0)
    ready = np.flatnonzero(runs == STILL_STEPS)
    return int(ready[0]) if ready.size else 0


def first_moved(objects: dict[int, np.ndarray], threshold: float) -> tuple[int | None, int]:
    """(the object that first leaves its resting place by more than `threshold`, that step); (None, T) if none
    does."""
    best, step = None, None
    for n, path in sorted(objects.items()):
        rest = rest_index(path)
        far = rest + np.flatnonzero(np.linalg.norm(path[rest:] - path[rest], axis=1) > threshold)
        if far.size and (step is None or far[0] < step):
            best, step = n, int(far[0])
    steps = len(next(iter(objects.values()))) if objects else 0
    return best, steps if step is None else step


def stays_near(path: np.ndarray, point: np.ndarray, radius: float, start: int, stop: int) -> int:
    """The first step in [start, stop] from which `path` stays within `radius` of `point` until `stop` (`stop` when
    the path is not near it at stop - 1)."""
    far = np.flatnonzero(np.linalg.norm(path[start:stop] - point, axis=1) > radius)
    return start if not far.size else start + int(far[-1]) + 1


def find_phases(
    hand: np.ndarray,
    objects: dict[int, np.ndarray],
    ends: dict[str, np.ndarray],
    settings: PhaseSettings,
) -> Phases:
    """The phases of a demonstration from its hand path [T, 3], its present objects' paths {n: [T, 3]} and the
    positions that could end it ({"goal": [3], "object:n": [3]}: the goal's, and the objects' that do not move)."""
    steps = len(hand)
    moved, contact = first_moved(objects, settings.moved)
    if moved is None:  # nothing moves (reach, a press): the path ends at whichever frame the hand ends nearest
        end = nearest(hand[-1], ends)
        arrive = stays_near(hand, hand[-1], settings.near, 0, steps) if end else steps
        return Phases(steps, None, arrive, steps, steps, end)
    arrive = stays_near(hand, hand[contact], settings.near, 0, contact)
    path = objects[moved]
    others = {k: v for k, v in ends.items() if k != f"object:{moved}"}
    end = "goal" if "goal" in others else nearest(path[-1], others)
    settle = stays_near(path, path[-1], settings.near, contact, steps) if end else steps
    return Phases(steps, moved, arrive, contact, max(settle, contact), end)


def nearest(point: np.ndarray, ends: dict[str, np.ndarray]) -> str | None:
    if not ends:
        return None
    return min(ends, key=lambda k: float(np.linalg.norm(ends[k] - point)))


def progress(hand: np.ndarray, start: int, stop: int, ramp: str) -> np.ndarray:
    """From 0 at `start` to 1 at `stop` (exclusive: the step `stop` is the first at 1): the hand's share of the path
    from start to stop travelled before each step ("path"), or the share of the steps ("time")."""
    n = stop - start
    if n <= 0:
        return np.zeros(0)
    if ramp == "time":
        return np.arange(n) / n
    seg = np.linalg.norm(np.diff(hand[start : stop + 1], axis=0), axis=1) if stop < len(hand) else None
    if seg is None:  # the ramp reaches the last step: measure up to it
        seg = np.append(np.linalg.norm(np.diff(hand[start:stop], axis=0), axis=1), 0.0)
    total = seg.sum()
    return np.concatenate([[0.0], np.cumsum(seg)[:-1]]) / total if total > 1e-9 else np.arange(n) / n


def hand_offsets(hand: np.ndarray, phases: Phases, moves: dict[str, np.ndarray], ramp: str) -> np.ndarray:
    """[T, 3]: where the new hand path lies from the demonstration's at each step: ramped from 0 to the moved
    object's displacement over the transit, that displacement while the hand works at the resting object, ramped to
    the end frame's displacement as the object travels, the end frame's once it is there. `moves`: each frame's
    displacement ("object:n", "goal")."""
    zero = np.zeros(3)
    first = moves.get(f"object:{phases.moved}", zero) if phases.moved else moves.get(phases.end or "", zero)
    last = moves.get(phases.end, first) if phases.end else first
    out = np.zeros((phases.steps, 3))
    s = progress(hand, 0, phases.arrive, ramp)
    out[: phases.arrive] = s[:, None] * first
    out[phases.arrive : phases.contact] = first
    s = progress(hand, phases.contact, phases.settle, ramp)
    out[phases.contact : phases.settle] = first + s[:, None] * (last - first)
    out[phases.settle :] = last if phases.moved else first
    return out
