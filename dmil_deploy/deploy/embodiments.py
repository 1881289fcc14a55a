"""What a bundle's spec says about the robot: observation layout, action channels, and the hold action.

`hold_action` is what a robot does with no fresh action (server late, stopped or gone): zero on the motion
channels, and on each gripper channel the last gripper command kept (a zero there could open the hand and drop
what it holds). `hold_action` below is the value before any command was sent.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class Embodiment:
    name: str
    obs_keys: tuple[tuple[str, int], ...]  # (key, dim) in observation order
    act_names: tuple[str, ...]
    motion_channels: tuple[int, ...]
    gripper_channels: tuple[int, ...]
    hold_action: tuple[float, ...]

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

    @property
    def obs_names(self) -> list[str]:
        return [f"{key}[{i}]" if dim > 1 else key for key, dim in self.obs_keys for i in range(dim)]

    def to_spec(self) -> dict:
        d = asdict(self)
        return {
            "embodiment": d["name"],
            "obs_keys": [{"key": k, "dim": n} for k, n in self.obs_keys],
            "obs_names": self.obs_names,
            "act_names": list(self.act_names),
            "channels": {"motion": list(self.motion_channels), "gripper": list(self.gripper_channels)},
            "hold_action": list(self.hold_action),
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
)

PANDA_ROBOSUITE = Embodiment(
    name="panda-robosuite",
    # robosuite 1.5 Panda, OSC_POSE: the 50-d proprioception, then canonical object slots (envs/robosuite/adapter.py
    # says which object is A and B in each task), then articulation scalars.
    obs_keys=(
        ("robot0_joint_pos", 7),
        ("robot0_joint_pos_cos", 7),
        ("robot0_joint_pos_sin", 7),
        ("robot0_joint_vel", 7),
        ("robot0_joint_acc", 7),
        ("robot0_eef_pos", 3),
        ("robot0_eef_quat", 4),
        ("robot0_eef_quat_site", 4),
        ("robot0_gripper_qpos", 2),
        ("robot0_gripper_qvel", 2),
        ("object_a_pos", 3),
        ("object_a_quat", 4),
        ("object_b_pos", 3),
        ("object_b_quat", 4),
        ("articulation", 2),
    ),
    act_names=("dx", "dy", "dz", "drx", "dry", "drz", "grip"),  # grip: +1 closes, -1 opens
    motion_channels=(0, 1, 2, 3, 4, 5),
    gripper_channels=(6,),
    hold_action=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0),
)

POINT_MASS = Embodiment(
    name="point-mass-synthetic",
    obs_keys=(("pos", 2),),
    act_names=("dx", "dy"),
    motion_channels=(0, 1),
    gripper_channels=(),
    hold_action=(0.0, 0.0),
)

EMBODIMENTS = {e.name: e for e in (SAWYER_METAWORLD, PANDA_ROBOSUITE, POINT_MASS)}  # which simulator: envs/registry.py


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
