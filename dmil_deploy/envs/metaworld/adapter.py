"""Meta-world v3 (Sawyer arm): official ML10 / ML45 splits, goal-observable tasks, scripted experts.

Observations are Meta-world's 39-d vector with the goal visible (obs[36:39]); the ML benchmarks hide it, but the
scripted experts read it, so demonstrations and evaluation both use the goal-observable environments (the
authors' choice too). Every reset draws a fresh goal/object variation from the episode's seed.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

SUITES = ("ML10", "ML45")


def suite_tasks(suite: str) -> dict[str, list[str]]:
    """{"train": [...], "test": [...]} for ML10 / ML45 (official Meta-world v3 splits), or a comma list."""
    if suite in SUITES:
        from metaworld import env_dict

        split = {"ML10": env_dict.ML10_V3, "ML45": env_dict.ML45_V3}[suite]
        return {"train": list(split["train"]), "test": list(split["test"])}
    names = [n.strip() for n in suite.split(",") if n.strip()]
    known = all_tasks()
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise ValueError(f"unknown Meta-world task(s) {unknown or suite!r}; suites: {SUITES}, tasks e.g. reach-v3")
    return {"train": names, "test": []}


def all_tasks() -> list[str]:
    from metaworld import env_dict

    return list(env_dict.ALL_V3_ENVIRONMENTS)


class MetaworldAdapter:
    """One Meta-world task, goal visible, a seeded variation per episode, with its scripted expert."""

    obs_dim, act_dim, max_steps = 39, 4, 500

    def __init__(self, task: str) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        import metaworld
        from metaworld.policies import ENV_POLICY_MAP

        key = f"{task}-goal-observable"
        if key not in metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE:
            raise ValueError(f"unknown Meta-world task {task!r}")
        self.task = task
        self.env = metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[key](seed=0)
        # Unfreeze the variation and draw it from the env's own seeded RNG (reproducible per seed).
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        self.policy = ENV_POLICY_MAP[task]()
        self.act_low = self.env.action_space.low.astype(np.float32)
        self.act_high = self.env.action_space.high.astype(np.float32)
        self.control_rate_hz = 1.0 / self.env.dt
        self.steps = 0

    def reset(self, seed: int) -> np.ndarray:
        self.env.seed(int(seed))
        obs, _ = self.env.reset()
        self.steps = 0
        return obs.astype(np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        if self.steps >= self.max_steps:
            raise RuntimeError(f"{self.task}: episode is over ({self.max_steps} steps); reset first")
        obs, _, _, _, info = self.env.step(np.asarray(action, dtype=np.float64))
        self.steps += 1
        return obs.astype(np.float32), bool(info["success"])

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "Constant(s) may be too high" from the experts
            return np.clip(self.policy.get_action(obs.astype(np.float64)), -1, 1).astype(np.float32)

    def score(self) -> dict[str, float]:
        return {}  # success is the whole measure of these tasks

    def close(self) -> None:
        self.env.close()
