"""What a bundle's spec says about the robot: observation layout, action channels, and the hold action.

An embodiment is data: a JSON file (`dmil-embodiment/1`, docs/embodiments.md) that names the robot and its version,
its observation slots in order (key, size, and optionally a kind, a least std and a least margin), its action
channels, which of them are grippers, and its hold action. This package's own robots are such files (`builtin/`);
a user's robot is a file of its own, given to `dmil train`, `dmil export` and `dmil-server` by path, and needs no
code change.

An embodiment has a version (`key`: "panda-robosuite/4"): its observation layout changes only with a new version.
A bundle records the key it was trained for; `check_spec` refuses one whose key or layout disagrees with the
registered embodiment of that name (a name without a version is version 1, as bundles wrote it before).

Each action channel has a kind (`velocity`, `delta`, `absolute`, `gripper`) that says what holding it means when
no fresh action arrives (server late, stopped or gone): zero on a velocity or delta channel, the last command on a
gripper (a zero there could open the hand), and on an absolute channel the last target applied, or before any the
robot's own reading of that joint (zero would send the arm across its workspace). `protocol.hold_action` computes it.

A slot may also say what its position is (`frame`: the hand, object n, the goal; `previous` for the frame before),
and the file what an action does to the hand (`action_model`): what demonstration generation (deploy/generate.py)
needs; a robot without them gets none.

The package: `embodiment.py` (the record), `files.py` (reading a file), `frames.py` (the frames and the action
model), `registry.py` (the known ones and checks).
"""

from dmil_deploy.embodiments.embodiment import (
    ACTION_KINDS,
    FILE_FORMAT,
    HELD_AT,
    MIN_STD,
    SLOT_KINDS,
    Embodiment,
    SlotKind,
    generic,
)
from dmil_deploy.embodiments.files import (
    FILE_FIELDS,
    NAME,
    SLOT_FIELDS,
    EmbodimentFileError,
    embodiment_from_dict,
    load_embodiment,
)
from dmil_deploy.embodiments.frames import ActionModel
from dmil_deploy.embodiments.registry import (
    BUILTIN,
    EMBODIMENTS,
    FRANKA_KITCHEN,
    PANDA_ROBOSUITE,
    POINT_MASS,
    SAWYER_METAWORLD,
    EmbodimentMismatch,
    check_robot,
    check_spec,
    parse_key,
    recorded_embodiment,
    register,
    resolve_embodiment,
)

__all__ = [
    "ACTION_KINDS", "BUILTIN", "EMBODIMENTS", "FILE_FIELDS", "FILE_FORMAT", "FRANKA_KITCHEN", "HELD_AT", "MIN_STD",
    "NAME", "PANDA_ROBOSUITE", "POINT_MASS", "SAWYER_METAWORLD", "SLOT_FIELDS", "SLOT_KINDS", "ActionModel",
    "Embodiment", "EmbodimentFileError", "EmbodimentMismatch", "SlotKind", "check_robot", "check_spec",
    "embodiment_from_dict", "generic", "load_embodiment", "parse_key", "recorded_embodiment", "register",
    "resolve_embodiment",
]  # fmt: skip
