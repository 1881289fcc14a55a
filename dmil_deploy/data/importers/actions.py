"""What an imported dataset's action channels are: each channel's kind (what holding it means: docs/embodiments.md),
the observation dimension that reads an absolute channel's joint, and the action bounds a bundle clips to.

The kinds come from the robot's embodiment file when it declares them, else `--action-kinds`, else the dataset's own
channel names where they say (LeRobot's `*.pos` motors are absolute targets, `*.vel` velocities). A dataset that says
nothing gets no default: a robot commanding absolute joint targets held at zero would be sent across its workspace,
so the import is refused until the kinds are given.

The bounds are the embodiment's declared physical limits of a channel where it has them, else the data's range widened
by `BOUND_MARGIN` of it on each side, so that a new task moving a little further than the recorded ones is served
rather than refused as `out_of_bounds`. The manifest says which each channel got.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dmil_deploy.embodiments import ACTION_KINDS, Embodiment, EmbodimentFileError, resolve_embodiment

BOUND_MARGIN = 0.1  # of a channel's range in the data, on each side, where no physical limit is declared


@dataclass(frozen=True)
class ActionChannels:
    kinds: tuple[str, ...]
    readings: tuple[int | None, ...]
    kinds_from: str  # "embodiment", "--action-kinds" or "the dataset's channel names"
    limits: tuple[tuple[float, float] | None, ...]  # declared physical limits, per channel

    def manifest(self, actions: np.ndarray) -> dict:
        """The manifest's action fields: kinds, readings, bounds and where each came from."""
        low, high = actions.min(0).astype(float), actions.max(0).astype(float)
        pad = BOUND_MARGIN * np.maximum(high - low, 1e-6)
        low, high = (low - pad).tolist(), (high + pad).tolist()
        bounds_from = []
        for c, limit in enumerate(self.limits):
            if limit is not None:
                low[c], high[c] = limit
            bounds_from.append("embodiment limits" if limit is not None else f"data range +{BOUND_MARGIN:g} of it")
        return {
            "action_kinds": list(self.kinds),
            "action_readings": list(self.readings),
            "action_kinds_from": self.kinds_from,
            "act_low": low,
            "act_high": high,
            "act_bounds_from": bounds_from,
        }


def embodiment_of(ref: str | None) -> Embodiment | None:
    """The embodiment `--embodiment` names, where this process can read it (a file, or a built-in key)."""
    if not ref:
        return None
    try:
        return resolve_embodiment(ref)
    except EmbodimentFileError:
        return None  # a key of a robot whose file is elsewhere: recorded as given, checked when training reads it


def resolve_channels(
    act_dim: int,
    embodiment: str | None,
    kinds: list[str] | None,
    readings: list[int] | None,
    named: tuple[list[str | None], list[int | None]] | None = None,
) -> ActionChannels:
    """The channels' kinds and readings from the embodiment, `--action-kinds`/`--action-readings`, or the dataset's
    names (`named`: a kind or None per channel, a reading or None per channel); ValueError when they disagree or
    when nothing says."""
    emb = embodiment_of(embodiment)
    given = _given(act_dim, kinds, readings) if kinds else None
    if emb is not None and emb.declares_action_kinds:
        if len(emb.act_names) != act_dim:
            raise ValueError(f"the embodiment {emb.key} has {len(emb.act_names)} action channels; the data {act_dim}")
        ours = ActionChannels(emb.action_kinds, emb.action_readings, "embodiment", emb.action_limits)
        if given is not None and given.kinds != ours.kinds:
            raise ValueError(f"--action-kinds {list(given.kinds)} disagrees with {emb.key}'s {list(ours.kinds)}")
        _agrees_with_names(ours, named)
        return ours
    if given is not None:
        _agrees_with_names(given, named)
        return given
    if named is not None and all(kind is not None for kind in named[0]):
        return _from_names(named)
    raise ValueError(
        f"what the {act_dim} action channels command is not recorded in the dataset: give --action-kinds (one of "
        f"{', '.join(ACTION_KINDS)} for every channel, or one per channel; absolute channels also --action-readings: "
        "the observation dimension that reads each one's joint), or an embodiment file that declares them. The kind "
        "decides what a robot is sent when no fresh action arrives: zero would send an absolute-position arm across "
        "its workspace"
    )


def _given(act_dim: int, kinds: list[str], readings: list[int] | None) -> ActionChannels:
    if len(kinds) not in (1, act_dim):
        raise ValueError(f"--action-kinds: give one kind, or one per action channel ({act_dim}); got {len(kinds)}")
    unknown = sorted(set(kinds) - set(ACTION_KINDS))
    if unknown:
        raise ValueError(f"--action-kinds: unknown kind(s) {unknown}; the kinds are {list(ACTION_KINDS)}")
    kinds = kinds * act_dim if len(kinds) == 1 else kinds
    absolute = [c for c, kind in enumerate(kinds) if kind == "absolute"]
    readings = list(readings or [])
    if len(readings) != len(absolute):
        raise ValueError(
            f"--action-readings: give one observation dimension per absolute channel ({len(absolute)}: channels "
            f"{absolute}), the one that reads its joint; got {len(readings)}"
        )
    per_channel: list[int | None] = [None] * act_dim
    for c, reading in zip(absolute, readings, strict=True):
        per_channel[c] = reading
    return ActionChannels(tuple(kinds), tuple(per_channel), "--action-kinds", (None,) * act_dim)


def _from_names(named: tuple[list[str | None], list[int | None]]) -> ActionChannels:
    kinds, readings = named
    missing = [c for c, (kind, r) in enumerate(zip(kinds, readings, strict=True)) if kind == "absolute" and r is None]
    if missing:
        raise ValueError(
            f"action channels {missing} are absolute joint targets, and no observation column of the same name reads "
            "their joints: give --action-kinds and --action-readings"
        )
    kinds_tuple = tuple(str(k) for k in kinds)
    return ActionChannels(kinds_tuple, tuple(readings), "the dataset's channel names", (None,) * len(kinds))


def _agrees_with_names(channels: ActionChannels, named: tuple[list[str | None], list[int | None]] | None) -> None:
    """Refuse kinds that contradict what the dataset's own names say (a `.pos` motor declared a velocity)."""
    if named is None:
        return
    wrong = [
        (c, said, kind)
        for c, (said, kind) in enumerate(zip(named[0], channels.kinds, strict=True))
        if said is not None and said != kind and not (said == "absolute" and kind == "gripper")
    ]
    if wrong:
        c, said, kind = wrong[0]
        raise ValueError(f"action channel {c}: the dataset names it as {said}, but {channels.kinds_from} says {kind}")


def kinds_from_names(action_names: list[str] | None, obs_names: list[str | None]) -> tuple[list, list] | None:
    """LeRobot's motor names: `<joint>.pos` an absolute target (read by the observation column of the same name),
    `<joint>.vel` a velocity; None when the dataset names no channels."""
    if not action_names:
        return None
    kinds: list[str | None] = []
    readings: list[int | None] = []
    for name in action_names:
        kind = "absolute" if name.endswith(".pos") else "velocity" if name.endswith(".vel") else None
        kinds.append(kind)
        readings.append(obs_names.index(name) if kind == "absolute" and name in obs_names else None)
    return kinds, readings


ARM_DIMS = {"OSC_POSE": 6, "IK_POSE": 6, "OSC_POSITION": 3}  # robosuite's controllers; a joint controller: all but one


def kinds_from_controller(env_args: dict, act_dim: int) -> tuple[list, list] | None:
    """robosuite's controller config in a robomimic file's env_args (1.4: `controller_configs` with `control_delta`;
    1.5: its `body_parts.right` with `input_type`): the arm's channels then the gripper's; None when it says none."""
    ctrl = (env_args.get("env_kwargs") or {}).get("controller_configs")
    if not isinstance(ctrl, dict):
        return None
    part = (ctrl.get("body_parts") or {}).get("right", ctrl) if isinstance(ctrl.get("body_parts"), dict) else ctrl
    kind = part.get("type")
    if not isinstance(kind, str):
        return None
    delta = part.get("control_delta", part.get("input_type", "delta") == "delta")
    arm = "velocity" if kind == "JOINT_VELOCITY" else "delta" if delta else "absolute"
    arm_dims = ARM_DIMS.get(kind, act_dim - 1)
    if act_dim - arm_dims not in (0, 1):
        return None
    kinds = [arm] * arm_dims + ["gripper"] * (act_dim - arm_dims)
    return kinds, [None] * act_dim
