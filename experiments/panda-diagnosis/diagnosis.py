"""What limits imitation on the Panda arm: single-task behaviour cloning per task, one observation choice at a time.

For each task of a collected robosuite suite (its training split only: held-out tasks are not looked at) and each
observation choice below, train plain behaviour cloning on that task's training demonstrations alone (the `bc`
variant, one task per batch, no adaptation) and roll the policy out on fresh evaluation episodes (the evaluation
seed range, the task's step limit). Single-task BC is the ceiling that meta-learning on the family can approach,
so this separates "the arm cannot imitate from this observation and these demonstrations" from "meta-learning
does not transfer".

Observation choices, all computed from what a demonstration collected with the first Panda layout holds
(`panda-robosuite/1`, 66-d: robosuite's proprio-state, then the object slots) and, for the previous action, from
its recorded actions (the previous step's clean expert action in a demonstration; the policy's own previous
action in a rollout; the open-hand hold action at the first step):

    as-collected   the observation as collected (any layout: data collected with panda-robosuite/2 takes only
                   this choice)
    no-vel-acc     without the joint velocities, joint accelerations and finger velocities (50-d)
    relative       no-vel-acc + each object slot's position relative to the grip site (56-d)
    prev-action    relative + the previous action (63-d)
    no-joints      prev-action without the joint positions and their cosines and sines (42-d: robomimic's choice
                   of end-effector pose, fingers and objects, plus the previous action)

    .venv/bin/python experiments/panda-diagnosis/diagnosis.py --data data/Panda5 \
        --out docs/results/panda-diagnosis/v1-observation.json

Prints one row per task and choice as it finishes; the JSON holds every episode's outcome.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from first_layout import PANDA_ROBOSUITE_V1 as V1  # this folder's module

S = V1.slices  # the choices are made from the first layout, which data/Panda5 was collected with
VEL_ACC = np.r_[S["robot0_joint_vel"], S["robot0_joint_acc"], S["robot0_gripper_qvel"]]
KEEP = np.setdiff1d(np.arange(V1.obs_dim), VEL_ACC)
JOINTS = np.r_[S["robot0_joint_pos"], S["robot0_joint_pos_cos"], S["robot0_joint_pos_sin"]]
NO_JOINTS = np.setdiff1d(KEEP, JOINTS)
START_ACTION = np.array(V1.hold_action, dtype=np.float32)  # the hand starts open, at rest


def _relative(obs: np.ndarray) -> np.ndarray:
    eef = obs[:, S["robot0_eef_pos"]]
    return np.concatenate([obs[:, S["object_a_pos"]] - eef, obs[:, S["object_b_pos"]] - eef], axis=1)


# name -> features(observations [T, 66], previous actions [T, 7]) -> [T, d]
CHOICES: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "as-collected": lambda obs, prev: obs,
    "no-vel-acc": lambda obs, prev: obs[:, KEEP],
    "relative": lambda obs, prev: np.concatenate([obs[:, KEEP], _relative(obs)], axis=1),
    "prev-action": lambda obs, prev: np.concatenate([obs[:, KEEP], _relative(obs), prev], axis=1),
    "no-joints": lambda obs, prev: np.concatenate([obs[:, NO_JOINTS], _relative(obs), prev], axis=1),
}


def previous_actions(actions: np.ndarray) -> np.ndarray:
    return np.concatenate([START_ACTION[None], actions[:-1]], axis=0)


def first_layout_adapter(task: str):
    """The robosuite adapter, observing in the first layout (panda-robosuite/1) that data/Panda5 was collected in:
    robosuite's 50-d proprio-state, then object A and B poses and the articulation scalars."""
    from dmil_deploy.envs.robosuite.adapter import RobosuiteAdapter

    class FirstLayout(RobosuiteAdapter):
        obs_keys, obs_dim = V1.obs_keys, V1.obs_dim

        def slot_values(self) -> dict[str, np.ndarray]:
            values = super().slot_values()
            values.update(self.env._get_observations(force_update=True))  # the proprio-state's parts, by key
            return values

    return FirstLayout(task)


class FeatureAdapter:
    """A robosuite adapter whose observations are one choice's features (it remembers the last action)."""

    def __init__(self, adapter, choice: str) -> None:
        self.inner, self.features = adapter, CHOICES[choice]
        for name in ("task", "act_dim", "act_low", "act_high", "control_rate_hz", "max_steps"):
            setattr(self, name, getattr(adapter, name))
        self.prev = START_ACTION

    def _obs(self, obs: np.ndarray) -> np.ndarray:
        return self.features(obs[None], self.prev[None])[0].astype(np.float32)

    def reset(self, seed: int) -> np.ndarray:
        self.prev = START_ACTION
        return self._obs(self.inner.reset(seed))

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        obs, success = self.inner.step(action)
        self.prev = np.asarray(action, dtype=np.float32)
        return self._obs(obs), success

    def close(self) -> None:
        self.inner.close()


def run_one(job: tuple) -> dict:
    """Train single-task BC on one task with one observation choice, then roll it out."""
    data, task, choice, steps, episodes, out_dir, first_layout = job
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)
    from dmil_deploy.algo.config import make_config
    from dmil_deploy.data.demos import Demo
    from dmil_deploy.data.format import read_task_file
    from dmil_deploy.deploy.hierarchy_policy import meta_trained_policy
    from dmil_deploy.envs.registry import SIMULATORS
    from dmil_deploy.envs.rollout import eval_seed, run_episode
    from dmil_deploy.train.export import bundle_from_checkpoint
    from dmil_deploy.train.trainer import Trainer

    demos = [
        Demo(CHOICES[choice](d.observations, previous_actions(d.actions)), d.actions, d.info)
        for d in read_task_file(Path(data) / "train" / f"{task}.npz")
    ]
    cfg = make_config("cpu", variant="bc", tasks_per_step=1, steps=steps, seed=0)
    run = Path(out_dir) / f"{task}-{choice}-{steps}"
    start = time.perf_counter()
    Trainer(cfg, {task: demos}, out_dir=run, control_rate_hz=20.0, progress=False).train()
    train_s = time.perf_counter() - start
    policy = meta_trained_policy(bundle_from_checkpoint(run), "numpy")
    env = first_layout_adapter(task) if first_layout else SIMULATORS["robosuite"].make_adapter(task)
    adapter = FeatureAdapter(env, choice)
    rows = [run_episode(adapter, policy, eval_seed(i)) for i in range(episodes)]
    adapter.close()
    return {
        "task": task,
        "choice": choice,
        "obs_dim": int(demos[0].observations.shape[1]),
        "demos": len(demos),
        "success": float(np.mean([e.success for e in rows])),
        "episodes": [{"seed": e.seed, "first_success": e.first_success, "steps": e.steps} for e in rows],
        "train_seconds": round(train_s, 1),
        "seconds": round(time.perf_counter() - start, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="a collected robosuite suite (dmil collect robosuite ...)")
    parser.add_argument("--out", required=True, help="the result JSON to write")
    parser.add_argument("--runs", default="runs/panda-diagnosis", help="where the BC checkpoints go")
    parser.add_argument("--choices", default=",".join(CHOICES), help=f"comma list of {list(CHOICES)}")
    parser.add_argument("--tasks", default=None, help="comma list (default: the suite's training split)")
    parser.add_argument("--steps", type=int, default=3000, help="BC training steps per run (default: 3000)")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per run (default: 20)")
    parser.add_argument("--workers", type=int, default=2, help="parallel runs, one thread each (default: 2)")
    parser.add_argument(
        "--measure-held-out",
        action="store_true",
        help="allow held-out tasks in --tasks: only to measure them once, after every choice is made",
    )
    args = parser.parse_args()
    manifest = json.loads((Path(args.data) / "manifest.json").read_text())
    tasks = args.tasks.split(",") if args.tasks else manifest["split"]["train"]
    held_out = sorted(set(tasks) & set(manifest["split"].get("test", [])))
    if held_out and not args.measure_held_out:
        sys.exit(f"{held_out} are held out in {args.data}: the diagnosis looks at training tasks only")
    choices = args.choices.split(",")
    unknown = [c for c in choices if c not in CHOICES]
    if unknown:
        sys.exit(f"unknown choice(s) {unknown}; choose from {list(CHOICES)}")
    layout = manifest.get("embodiment", V1.key)  # data collected before embodiment versions is the first layout
    first_layout = layout == V1.key
    if not first_layout and choices != ["as-collected"]:
        sys.exit(f"{args.data} was collected for {layout}: only --choices as-collected applies to it")
    jobs = [(args.data, t, c, args.steps, args.episodes, args.runs, first_layout) for t in tasks for c in choices]
    results = []
    with ProcessPoolExecutor(args.workers) as pool:
        for r in pool.map(run_one, jobs):
            results.append(r)
            print(f"{r['task']:<18} {r['choice']:<13} {r['obs_dim']:3d}-d  success {r['success']:.2f}  "
                  f"({r['train_seconds']:.0f} s training, {r['seconds']:.0f} s in all)", flush=True)  # fmt: skip
    out = {
        "data": args.data,
        "embodiment": layout,
        "protocol": {
            "method": "single-task BC (variant bc, cpu preset, one task per batch, no adaptation)",
            "steps": args.steps,
            "episodes": args.episodes,
            "seeds": "evaluation range (envs/rollout.py eval_seed 0..episodes-1)",
            "tasks": tasks,
            "held_out_measured": held_out,
        },
        "results": results,
    }
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
