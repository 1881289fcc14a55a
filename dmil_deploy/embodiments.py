"""What a bundle's spec says about the robot: observation layout, action channels, and the hold action.

An embodiment has a version (`key`: "panda-robosuite/4"): its observation layout changes only with a new version.
A bundle records the key it was trained for; `check_spec` refuses one whose key or layout disagrees with this
package's embodiment of that name (a name without a version is version 1, as bundles wrote it before).

`hold_action` is what a robot does with no fresh action (server late, stopped or gone): zero on the motion
channels, and on each gripper channel the last gripper command kept (a zero there could open the hand and drop
what it holds). `hold_action` below is the value before any command was sent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MIN_STD = 1e-3  # the normaliser's least std (data/demos.py) where an embodiment sets no floor


@dataclass(frozen=True)
class SlotKind:
    """What the values of a kind of observation slot can be, for the observation limits: the least margin the limits
    keep beyond the training range, in the slot's own units, and the range the values physically have (the limits
    never reach past it)."""

    least_margin: float = 0.0
    low: float = -math.inf
    high: float = math.inf


# The observation limits are the training range widened by 10 training stds (deploy/bundle.py). Where a channel
# barely moved in training (an object that never turned) its std is a floor of 1e-3 and the limits are a few
# hundredths wide, so a cube turned a little more than the training cubes were would be refused; these kinds keep a
# least margin instead. A unit quaternion's or a rotation matrix's components lie in [-1, 1]; 0.1 past the training
# range is a turn of about 6-11 degrees more than training saw, while a 30-degree turn of an object that never
# turned (0.26 on a quaternion component) stays refused. Set on the training tasks' expert demonstrations
# (experiments/obs-limits).
SLOT_KINDS = {
    "quaternion": SlotKind(0.1, -1.0, 1.0),
    "rotation": SlotKind(0.1, -1.0, 1.0),
}


@dataclass(frozen=True)
class Embodiment:
    name: str
    obs_keys: tuple[tuple[str, int], ...]  # (key, dim) in observation order
    act_names: tuple[str, ...]
    motion_channels: tuple[int, ...]
    gripper_channels: tuple[int, ...]
    hold_action: tuple[float, ...]
    version: int = 1
    # The least std the normaliser gives a slot's dimensions, in the slot's units ({} : MIN_STD everywhere). A slot
    # that may not move in training (an object no training demonstration touches) is then read on the scale of
    # its motion when a demonstration moves it, and its observation limits (training range +- 10 stds) span that
    # motion: a std of 1e-4 from sensor noise alone would refuse every such demonstration.
    obs_std_floor: tuple[tuple[str, float], ...] = ()
    # The kind of each slot that has one (SLOT_KINDS): a least margin and a physical range for its limits.
    obs_kinds: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        slots = {key for key, _ in self.obs_keys}
        for what, pairs in (("obs_std_floor", self.obs_std_floor), ("obs_kinds", self.obs_kinds)):
            unknown = sorted({key for key, _ in pairs} - slots)
            if unknown:
                raise ValueError(f"embodiment {self.name}: {what} names slots it does not have: {unknown}")
        bad = sorted({kind for _, kind in self.obs_kinds} - set(SLOT_KINDS))
        if bad:
            raise ValueError(f"embodiment {self.name}: unknown slot kinds {bad}; known: {sorted(SLOT_KINDS)}")

    @property
    def key(self) -> str:
        """name/version, as bundle specs record it."""
        return f"{self.name}/{self.version}"

    @property
    def obs_dim(self) -> int:
        return sum(dim for _, dim in self.obs_keys)

    @property
    def slices(self) -> dict[str, slice]:
        """Where each key lies in the observation vector."""
        out, start = {}, 0
        for key, dim in self.obs_keys:
            out[key], start = slice(start, start + dim), start + dim
        return out

    def min_obs_std(self) -> np.ndarray:
        """The normaliser's least std per observation dimension (`obs_std_floor`, else MIN_STD)."""
        floor = dict(self.obs_std_floor)
        return np.concatenate([np.full(dim, floor.get(key, MIN_STD), np.float64) for key, dim in self.obs_keys])

    def slot_kinds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per observation dimension, from its slot's kind: (least margin, physical low, physical high)."""
        kinds = dict(self.obs_kinds)
        rows = [SLOT_KINDS.get(kinds.get(key, ""), SlotKind()) for key, dim in self.obs_keys for _ in range(dim)]
        return tuple(np.array([getattr(r, f) for r in rows], np.float64) for f in ("least_margin", "low", "high"))

    @property
    def obs_names(self) -> list[str]:
        return [f"{key}[{i}]" if dim > 1 else key for key, dim in self.obs_keys for i in range(dim)]

    def to_spec(self) -> dict:
        return {
            "embodiment": self.key,
            "obs_keys": [{"key": k, "dim": n} for k, n in self.obs_keys],
            "obs_names": self.obs_names,
            "act_names": list(self.act_names),
            "channels": {"motion": list(self.motion_channels), "gripper": list(self.gripper_channels)},
            "hold_action": list(self.hold_action),
            "obs_kinds": dict(self.obs_kinds),
        }


SAWYER_METAWORLD = Embodiment(
    name="sawyer-metaworld",
    # Meta-world v3: this frame (hand, gripper opening, two objects), the previous frame, and the goal.
    obs_keys=(
        ("hand_pos", 3),
        ("gripper_distance", 1),
        ("obj1_pos", 3),
        ("obj1_quat", 4),
        ("obj2_pos", 3),
        ("obj2_quat", 4),
        ("prev_hand_pos", 3),
        ("prev_gripper_distance", 1),
        ("prev_obj1_pos", 3),
        ("prev_obj1_quat", 4),
        ("prev_obj2_pos", 3),
        ("prev_obj2_quat", 4),
        ("goal_pos", 3),
    ),
    act_names=("dx", "dy", "dz", "grip"),  # grip: -1 open, +1 close
    motion_channels=(0, 1, 2),
    gripper_channels=(3,),
    hold_action=(0.0, 0.0, 0.0, -1.0),
    obs_kinds=tuple((f"{prev}obj{i}_quat", "quaternion") for prev in ("", "prev_") for i in (1, 2)),
)

PANDA_ROBOSUITE = Embodiment(
    name="panda-robosuite",
    # robosuite 1.5 Panda, OSC_POSE, made for imitation (docs/results/panda.md, the Panda diagnosis): the arm's joint
    # angles, the grip site's pose (its rotation matrix: a quaternion of the top-down hand flips sign), the fingers,
    # then per object slot its pose and its position and rotation relative to the grip site (the rotation shows the
    # turn a grasp needs, which policies failed to read from the two absolute orientations; envs/robosuite/adapter.py
    # says which object is A and B in each task; a task without B repeats A there), articulation scalars, and the
    # action the robot executed last (the hold action before the first), which shows the phase a scripted expert is in.
    obs_keys=(
        ("robot0_joint_pos", 7),
        ("robot0_eef_pos", 3),
        ("robot0_eef_rot", 9),
        ("robot0_gripper_qpos", 2),
        ("robot0_gripper_qvel", 2),
        ("object_a_pos", 3),
        ("object_a_quat", 4),
        ("object_a_to_eef_pos", 3),
        ("object_a_rot_in_eef", 9),
        ("object_b_pos", 3),
        ("object_b_quat", 4),
        ("object_b_to_eef_pos", 3),
        ("object_b_rot_in_eef", 9),
        ("articulation", 2),
        ("prev_action", 7),
    ),
    act_names=("dx", "dy", "dz", "drx", "dry", "drz", "grip"),  # grip: +1 closes, -1 opens
    motion_channels=(0, 1, 2, 3, 4, 5),
    gripper_channels=(6,),
    hold_action=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0),
    # 1: the 66-d layout of robosuite's proprio-state (joint velocities and accelerations) + object poses;
    # 2: this layout (52-d) without the two object_*_rot_in_eef slots; 3: this layout with zeros in an absent
    # object's slots (4 repeats object A there)
    version=4,
    obs_kinds=tuple(
        (key, "quaternion" if key.endswith("quat") else "rotation")
        for key in ("robot0_eef_rot", "object_a_quat", "object_a_rot_in_eef", "object_b_quat", "object_b_rot_in_eef")
    ),
)

FRANKA_KITCHEN = Embodiment(
    name="franka-kitchen",
    # gymnasium-robotics FrankaKitchen-v1, its 59-d `observation` as it is (no goal, no task information): the 9
    # robot joints (7 arm, 2 fingers) and their velocities, then the kitchen's 21 object joint positions (qpos[9:30]:
    # burner knobs 9-16, light switch 17-18, slide cabinet 19, hinge cabinet 20-21, microwave 22, kettle 23-29 as a
    # free joint, position then quaternion) and their 20 velocities (the kettle's free joint has 6).
    obs_keys=(("robot_joint_pos", 9), ("robot_joint_vel", 9), ("object_qpos", 21), ("object_qvel", 20)),
    act_names=(*(f"joint{i}_vel" for i in range(1, 8)), "finger_left_vel", "finger_right_vel"),
    # Every channel is a joint velocity, the fingers' too: zero holds each joint where it is, so there is no
    # gripper channel whose last command must be kept (docs/protocol.md).
    motion_channels=tuple(range(9)),
    gripper_channels=(),
    hold_action=(0.0,) * 9,
    # Each Kitchen split leaves one object unmoved in training; the objects that move have stds of 0.02-0.47
    # (positions) and 0.03-0.14 (velocities) over the 36 training orders (experiments/kitchen-std-floor/measure.py).
    obs_std_floor=(("object_qpos", 0.1), ("object_qvel", 0.5)),
)

POINT_MASS = Embodiment(
    name="point-mass-synthetic",
    obs_keys=(("pos", 2),),
    act_names=("dx", "dy"),
    motion_channels=(0, 1),
    gripper_channels=(),
    hold_action=(0.0, 0.0),
)

# Which simulator has which: envs/registry.py.
EMBODIMENTS = {e.name: e for e in (SAWYER_METAWORLD, PANDA_ROBOSUITE, FRANKA_KITCHEN, POINT_MASS)}


def min_obs_std_of(key: str | None, obs_dim: int) -> np.ndarray | None:
    """The normaliser's floor for data collected for embodiment `key` (None: not one of ours, or another size)."""
    ours = EMBODIMENTS.get(parse_key(key)[0]) if key else None
    return ours.min_obs_std() if ours is not None and ours.obs_dim == obs_dim else None


class EmbodimentMismatch(ValueError):
    """Observations laid out for one embodiment version offered to a model or robot expecting another."""


def parse_key(key: str) -> tuple[str, int]:
    """ "panda-robosuite/4" -> ("panda-robosuite", 4); a name without a version is version 1."""
    name, _, version = str(key).partition("/")
    if version and not version.isdigit():
        raise EmbodimentMismatch(f"embodiment {key!r}: the version after '/' must be a number")
    return name, int(version or 1)


def _layout(obs_keys) -> list[tuple[str, int]]:
    return [(k["key"], int(k["dim"])) if isinstance(k, dict) else (k[0], int(k[1])) for k in obs_keys]


def check_spec(spec: dict) -> None:
    """A spec naming one of this package's embodiments must name its current version and carry its layout
    (EmbodimentMismatch names both). Specs of other robots (generic, a user's own) are not checked."""
    name, version = parse_key(spec.get("embodiment", "generic"))
    ours = EMBODIMENTS.get(name)
    if ours is None:
        return
    theirs = _layout(spec.get("obs_keys") or [])
    if version != ours.version:
        raise EmbodimentMismatch(
            f"made for {name}/{version} ({sum(d for _, d in theirs)}-d observation), but this package's {name} is "
            f"{ours.key} ({ours.obs_dim}-d: {', '.join(k for k, _ in ours.obs_keys)}): the observations differ; "
            f"train on demonstrations collected for {ours.key}"
        )
    if theirs != list(ours.obs_keys):
        pairs = enumerate(zip(theirs, ours.obs_keys, strict=False))
        diff = next((i for i, (a, b) in pairs if a != b), min(len(theirs), len(ours.obs_keys)))
        raise EmbodimentMismatch(
            f"names {ours.key} but its obs_keys disagree with that version's from slot {diff} "
            f"({theirs[diff : diff + 2]} against {list(ours.obs_keys[diff : diff + 2])})"
        )


def check_robot(spec: dict, expected: str) -> None:
    """The robot produces observations for embodiment `expected` (name/version): refuse a spec naming another."""
    served, produced = parse_key(spec.get("embodiment", "generic")), parse_key(expected)
    if served != produced:
        raise EmbodimentMismatch(
            f"the server's model is for {served[0]}/{served[1]}, but this robot produces {produced[0]}/{produced[1]} "
            "observations"
        )


def generic(obs_dim: int, act_dim: int, gripper_channels: tuple[int, ...] = ()) -> Embodiment:
    """A user's robot without a registered embodiment: flat observation, numbered action channels."""
    return Embodiment(
        name="generic",
        obs_keys=(("state", obs_dim),),
        act_names=tuple(f"a{i}" for i in range(act_dim)),
        motion_channels=tuple(i for i in range(act_dim) if i not in gripper_channels),
        gripper_channels=gripper_channels,
        hold_action=(0.0,) * act_dim,
    )
