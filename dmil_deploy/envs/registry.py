"""The simulators, by name: the one place that maps `metaworld` / `robosuite` / `kitchen` to their code. A
simulator's module (and its packages: metaworld, robosuite, gymnasium-robotics, mujoco) is imported only when it
is used."""

from __future__ import annotations

import importlib
from dataclasses import dataclass


@dataclass(frozen=True)
class Simulator:
    name: str
    description: str
    module: str  # holds `suite_tasks(suite)` and the adapter class
    adapter: str
    embodiment: str  # the name of its robot's embodiment (dmil_deploy/embodiments/builtin), which bundles record
    # The observation slots that place a variation's scene (the object, the goal), which each episode draws anew:
    # `dmil evaluate` records how far each episode's scene lies from its demonstrations' (none: a fixed scene).
    scene: tuple[str, ...] = ()
    # The slots `dmil evaluate --playback lookup` compares states by (none: the whole observation).
    lookup: tuple[str, ...] = ()

    def _module(self):
        return importlib.import_module(self.module)

    def make_adapter(self, task: str):
        """The adapter of one task: seeded reset, step, success, scripted expert (dmil_deploy/envs/base.py)."""
        return getattr(self._module(), self.adapter)(task)

    def suite_tasks(self, suite: str) -> dict[str, list[str]]:
        """A suite's split: {"train": [...], "test": [...]}."""
        return self._module().suite_tasks(suite)

    def stages(self, task: str, observations) -> list[tuple[int, str]]:
        """(step, name) of each stage a recorded episode completed, where the simulator can tell from its
        observations (Kitchen: the sub-tasks); [] otherwise."""
        stages = getattr(self._module(), "stages", None)
        return stages(task, observations) if stages else []


SIMULATORS: dict[str, Simulator] = {
    "metaworld": Simulator(
        "metaworld",
        "Meta-world Sawyer arm",
        "dmil_deploy.envs.metaworld.adapter",
        "MetaworldAdapter",
        "sawyer-metaworld",
        scene=("obj1_pos", "goal_pos"),
    ),
    "robosuite": Simulator(
        "robosuite",
        "robosuite's Panda arm",
        "dmil_deploy.envs.robosuite.adapter",
        "RobosuiteAdapter",
        "panda-robosuite",
        scene=("object_a_pos", "object_b_pos"),
    ),
    "kitchen": Simulator(
        "kitchen",
        "gymnasium-robotics FrankaKitchen-v1 (Franka arm, joint velocity)",
        "dmil_deploy.envs.kitchen.adapter",
        "KitchenAdapter",
        "franka-kitchen",
        lookup=("robot_joint_pos", "object_qpos"),  # the joints and the objects, not their velocities
    ),
}


# The embodiment of each source of training data: the simulators, and the synthetic family (no simulator).
EMBODIMENT_OF = {**{s.name: s.embodiment for s in SIMULATORS.values()}, "synthetic": "point-mass-synthetic"}


def simulator(name: str) -> Simulator:
    if name not in SIMULATORS:
        raise ValueError(f"unknown simulator {name!r}; choose one of {sorted(SIMULATORS)}")
    return SIMULATORS[name]


def task_split(manifest: dict, split_of: str | None = None) -> dict[str, list[str]]:
    """The collected tasks' split ({"train": [...], "test": [...]}): the manifest's, or that of the suite `split_of`
    of the data's simulator, which must be a subset of the collected tasks (one Kitchen collection serves the four
    Kitchen splits)."""
    if not split_of:
        return manifest.get("split", {})
    env = manifest.get("env")
    if not env:
        raise ValueError(f"--split-of {split_of}: the data's manifest names no simulator")
    split = simulator(env).suite_tasks(split_of)
    collected = set(manifest.get("tasks", {}))
    missing = [t for tasks in split.values() for t in tasks if t not in collected]
    if missing:
        raise ValueError(
            f"suite {split_of!r} needs tasks this data does not hold: {missing} (collect them: "
            f"`dmil collect {env} --suite {split_of}`)"
        )
    return split
