"""Demonstrations at new object and goal positions from ONE demonstration, in state space (MimicGen's and DemoGen's
idea without their simulator: the server has none).

The embodiment declares which observation slots are positions of the hand, of each object and of the goal, and what
an action does to the hand (docs/embodiments.md#frames-and-the-action-model). From the demonstration's own state the
phases are found (generate_phases.py): the hand's transit to the object, its approach to the resting object, the
object moving with the hand (from the step it first leaves its start by > 1 cm), the end tied to the goal. Each phase
is moved with its frame, the transits ramping between them. Every slot with a frame moves with it: the hand by the
path's offset, a resting object by its own displacement and a moved one with the hand, previous-frame slots a step
behind, the goal by its displacement, a difference slot by both. The hand channels of each action are recomputed
from the new path with the action model, plus the demonstration's own residual (its action beyond its path's
change), so the demonstration at its own positions comes back unchanged. Pure numpy: no simulator, no torch.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from dmil_deploy.deploy.generate_phases import Phases, PhaseSettings, find_phases, hand_offsets, rest_index
from dmil_deploy.embodiments.frames import frame_parts

DEFAULT = PhaseSettings()


class GenerationUnavailable(ValueError):
    """The embodiment does not declare what generation needs (the hand's slot, an action model)."""


@dataclass(frozen=True)
class SlotFrame:
    """One observation slot that moves with frames: its dimensions, the position frames it is (two for a
    difference: plus the first, minus the second; none for the action frame), and whether it lags a step."""

    dims: np.ndarray
    parts: tuple[str, ...]
    previous: bool


@dataclass(frozen=True)
class Layout:
    """What generation reads of an embodiment or a bundle's spec."""

    hand: np.ndarray  # the current hand position's dimensions
    positions: dict[str, np.ndarray]  # "object:n" / "goal" -> its current slot's dimensions
    slots: tuple[SlotFrame, ...]
    hand_channels: tuple[int, ...]
    scale: float
    act_low: np.ndarray | None = None  # the generated actions are kept within these (None: not limited)
    act_high: np.ndarray | None = None


def layout_of(emb) -> Layout:
    """An embodiment's layout (GenerationUnavailable naming what it lacks)."""
    model = emb.action_model.to_dict() if emb.action_model else None
    limits = [lim or (-np.inf, np.inf) for lim in emb.action_limits]
    low, high = np.array([a for a, _ in limits]), np.array([b for _, b in limits])
    return layout_from_keys(emb.spec_obs_keys(), model, emb.key, low, high)


def layout_from_spec(spec: dict[str, Any]) -> Layout:
    """A bundle spec's layout: its obs_keys' frames, its action_model, its act_bounds as the action limits."""
    bounds = spec.get("act_bounds") or {}
    low = np.asarray(bounds["low"], np.float64) if "low" in bounds else None
    high = np.asarray(bounds["high"], np.float64) if "high" in bounds else None
    keys, model = spec.get("obs_keys") or [], spec.get("action_model")
    return layout_from_keys(keys, model, spec.get("embodiment", "?"), low, high)


def layout_from_keys(keys: list[dict], model: dict | None, name: str, low=None, high=None) -> Layout:
    slots, positions, hand, start = [], {}, None, 0
    for slot in keys:
        dims, start = np.arange(start, start + int(slot["dim"])), start + int(slot["dim"])
        if "frame" not in slot:
            continue
        parts, previous = frame_parts(slot["frame"]), bool(slot.get("previous", False))
        slots.append(SlotFrame(dims, parts, previous))
        if not previous and slot["frame"] == "hand":
            hand = dims
        elif not previous and len(parts) == 1:
            positions[parts[0]] = dims
    if hand is None or model is None:
        missing = (("the hand's slot", hand is None), ("an action model", not model))
        lacks = " and ".join(what for what, gone in missing if gone)
        raise GenerationUnavailable(
            f"embodiment {name} does not declare {lacks}: demonstrations cannot be generated for it (declare the "
            "slots' frames and the action_model in its file: docs/embodiments.md#frames-and-the-action-model)"
        )
    return Layout(hand, positions, tuple(slots), tuple(model["hand_displacement"]), float(model["scale"]), low, high)


@dataclass
class Target:
    """Where the new demonstration's frames start: {"object:n": [3], "goal": [3]} (a frame not named stays)."""

    positions: dict[str, np.ndarray]


def target_of(obs: np.ndarray, layout: Layout) -> Target:
    """The resting positions of a scene's frames (`rest_positions`), from its observations [T, obs_dim] or its first
    one: a demonstration's own (generation then gives it back), or another scene's."""
    return Target(rest_positions(np.atleast_2d(obs), layout))


@dataclass
class GenerationRecord:
    """What generation made, for the adaptation report: how many demonstrations, from which phases of the source
    (step spans), the object that moved and the frame its end was tied to, and how many action steps hit the
    action limits (their excess carried to the next steps)."""

    generated: int
    source_steps: int
    phases: dict[str, list[int]] = field(default_factory=dict)
    moved_object: int | None = None
    end_frame: str | None = None
    clipped_steps: int = 0
    mean_displacement_m: float = 0.0  # of the moved object (or the end frame) from the source's position

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def present(obs: np.ndarray, layout: Layout) -> dict[str, np.ndarray]:
    """The paths of the frames that are there: an all-zero slot is an absent object (Meta-world's unused obj2)."""
    return {k: obs[:, d].astype(np.float64) for k, d in layout.positions.items() if np.abs(obs[:, d]).max() > 0}


def rest_positions(obs: np.ndarray, layout: Layout) -> dict[str, np.ndarray]:
    """Each present frame's position where it first rests (generate_phases.rest_index): what a target moves."""
    return {k: v[rest_index(v)] for k, v in present(obs, layout).items()}


def phases_of(obs: np.ndarray, layout: Layout, settings: PhaseSettings = DEFAULT) -> Phases:
    """The demonstration's phases (generate_phases.find_phases) from its hand, object and goal slots."""
    paths = present(obs, layout)
    objects = {int(k.split(":")[1]): v for k, v in paths.items() if k.startswith("object:")}
    ends = rest_positions(obs, layout)
    return find_phases(obs[:, layout.hand].astype(np.float64), objects, ends, settings)


def frame_offsets(obs: np.ndarray, layout: Layout, target: Target, phases: Phases, hand: np.ndarray) -> dict:
    """[T, 3] per frame: the hand by `hand`; the moved object by its displacement until it moves, then with the hand;
    every other present frame by its displacement; an absent one stays."""
    out = {"hand": hand}
    for key, move in displacements(obs, layout, target).items():
        out[key] = np.tile(move, (len(obs), 1))
        if key == f"object:{phases.moved}":
            out[key][phases.contact :] = hand[phases.contact :]
    return out


def displacements(obs: np.ndarray, layout: Layout, target: Target) -> dict[str, np.ndarray]:
    rest = rest_positions(obs, layout)
    return {k: np.asarray(target.positions.get(k, v), np.float64) - v for k, v in rest.items()}


def recompute_actions(actions: np.ndarray, offsets: np.ndarray, layout: Layout) -> tuple[np.ndarray, np.ndarray, int]:
    """(new actions, the offsets the new actions realise, steps clipped). Each hand channel gets scale x the change
    of the offset (the new path's change minus the old one's: the demonstration's residual stays). Where that passes
    the action limits the action is clipped and the rest carried to the next step, and the realised path lags."""
    new, realised = actions.astype(np.float64).copy(), offsets.copy()
    realised[0] = 0.0  # the hand starts where the robot's is; an offset wanted at once is caught up by the actions
    ch, scale = list(layout.hand_channels), layout.scale
    low = layout.act_low[ch] if layout.act_low is not None else np.full(len(ch), -np.inf)
    high = layout.act_high[ch] if layout.act_high is not None else np.full(len(ch), np.inf)
    clipped = 0
    for t in range(len(actions) - 1):
        # toward the wanted offset from where the path is: what a clip held back is asked for again next step
        want = new[t, ch] + scale * (offsets[t + 1] - realised[t])
        got = np.clip(want, np.minimum(low, new[t, ch]), np.maximum(high, new[t, ch]))  # never tighter than the demo
        clipped += int(np.any(got != want))
        new[t, ch] = got
        realised[t + 1] = realised[t] + (got - actions[t, ch]) / scale
    return new, realised, clipped


def move_observations(obs: np.ndarray, layout: Layout, moves: dict[str, np.ndarray], act_change: np.ndarray):
    """Each slot with a frame moved by its frame's offset (a previous slot by the offset a step before; a difference
    slot by the first frame's minus the second's; the previous-action slot by the change of the action before)."""
    out = obs.astype(np.float64).copy()
    for slot in layout.slots:
        if not slot.parts:  # the previous action
            change = np.vstack([np.zeros((1, act_change.shape[1])), act_change[:-1]])
        else:
            change = moves.get(slot.parts[0], 0.0) - (moves.get(slot.parts[1], 0.0) if len(slot.parts) == 2 else 0.0)
            change = np.broadcast_to(change, (len(obs), len(slot.dims)))
            if slot.previous:
                change = np.vstack([change[:1], change[:-1]])
        out[:, slot.dims] += change
    return out


def generate(
    obs: np.ndarray,
    actions: np.ndarray,
    target: Target,
    layout: Layout,
    settings: PhaseSettings = DEFAULT,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """One demonstration (observations [T, obs_dim], actions [T, act_dim]) carried to `target`: (observations,
    actions, {"phases", "clipped_steps"}), float32 like the source."""
    phases = phases_of(obs, layout, settings)
    moves = displacements(obs, layout, target)
    hand = hand_offsets(obs[:, layout.hand].astype(np.float64), phases, moves, settings.ramp)
    new_actions, hand, clipped = recompute_actions(actions, hand, layout)
    offsets = frame_offsets(obs, layout, target, phases, hand)
    new_obs = move_observations(obs, layout, offsets, new_actions - actions)
    return new_obs.astype(obs.dtype), new_actions.astype(actions.dtype), {"phases": phases, "clipped_steps": clipped}


def generate_many(
    obs: np.ndarray,
    actions: np.ndarray,
    targets: list[Target],
    layout: Layout,
    settings: PhaseSettings = DEFAULT,
) -> tuple[list[tuple[np.ndarray, np.ndarray]], GenerationRecord]:
    """One demonstration per target, and the record of what was made."""
    made, clipped, moved = [], 0, []
    phases = phases_of(obs, layout, settings)
    key = f"object:{phases.moved}" if phases.moved else phases.end
    for target in targets:
        new_obs, new_actions, info = generate(obs, actions, target, layout, settings)
        made.append((new_obs, new_actions))
        clipped += info["clipped_steps"]
        moved.append(float(np.linalg.norm(displacements(obs, layout, target).get(key or "", np.zeros(3)))))
    record = GenerationRecord(
        len(made), len(obs), phases.spans(), phases.moved, phases.end, clipped, float(np.mean(moved)) if moved else 0.0
    )
    return made, record


def sample_targets(
    obs: np.ndarray,
    layout: Layout,
    low: np.ndarray,
    high: np.ndarray,
    count: int,
    seed: int,
    radius: float = 0.1,
    goal_with_object: bool = False,
) -> list[Target]:
    """`count` targets from `seed` around a demonstration's resting positions (`obs`: its observations): each
    present object moved within +-radius in x and y (it stays on its surface),
    the goal within +-radius in x, y and z (or by object 1's move: `goal_with_object`, for tasks whose goal is fixed
    to the object), each clipped to the training range of its slot ([low, high]: a bundle's obs_bounds)."""
    rng = np.random.default_rng(seed)
    start = rest_positions(np.atleast_2d(obs), layout)
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    out = []
    for _ in range(count):
        moves = {k: rng.uniform(-radius, radius, 3) * (1.0, 1.0, float(k == "goal")) for k in sorted(start)}
        if goal_with_object and "goal" in moves:
            moves["goal"] = moves.get(min((k for k in moves if k != "goal"), default="goal"), moves["goal"])
        dims = layout.positions
        out.append(Target({k: np.clip(start[k] + m, low[dims[k]], high[dims[k]]) for k, m in moves.items()}))
    return out


def generate_around(
    obs: np.ndarray, actions: np.ndarray, layout: Layout, low: np.ndarray, high: np.ndarray, count: int, seed: int
) -> tuple[list[tuple[np.ndarray, np.ndarray]], GenerationRecord]:
    """`count` demonstrations from one, at targets drawn from `seed` around its own positions within [low, high]
    (the training range of the slots): what adaptation adds to its batch, and meta-training to its inner batches."""
    return generate_many(obs, actions, sample_targets(obs, layout, low, high, count, seed=seed), layout)
