"""The first Panda observation layout (`panda-robosuite/1`), retired from the package: robosuite's 50-d
proprio-state, then the object slots, which bundles named "panda-robosuite" before embodiments had versions. Only
this study reads data collected with it (data/Panda5); the package refuses bundles that name it."""

from dmil_deploy.embodiments import PANDA_ROBOSUITE, Embodiment

PANDA_ROBOSUITE_V1 = Embodiment(
    name="panda-robosuite",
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
    act_names=PANDA_ROBOSUITE.act_names,
    motion_channels=PANDA_ROBOSUITE.motion_channels,
    gripper_channels=PANDA_ROBOSUITE.gripper_channels,
    hold_action=PANDA_ROBOSUITE.hold_action,
    version=1,
)
