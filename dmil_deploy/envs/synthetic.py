"""A synthetic task family whose sub-skill structure is known by construction.

A 2-D point mass; the observation is [x, y, cx, cy] and the action a displacement (dx, dy). Three sub-skills
are shared by every task, each a constant-speed motion with a little state-dependent steering:

    0  east        (v, 0)
    1  north       (0, v)
    2  north-east  (v, v) / sqrt(2)

A task is an ordered pair of distinct skills (first, second) and a threshold d: the expert runs `first` while
that skill's progress coordinate (x, y or (x + y) / sqrt(2)) is below d, then `second`. Every skill moves
every progress coordinate forwards, so the switch happens once and depends on the state only, as DMIL's high
level assumes; where it happens and which skill comes first differ per task. A task also has a context
(cx, cy) that the observation (the 2-D position) does not include, so nothing but the demonstration tells a
policy which task it is in. Every demonstration carries its true skill labels in `info["skills"]`.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import permutations
from typing import TYPE_CHECKING

import numpy as np

from dmil_deploy.data.demos import Demo

if TYPE_CHECKING:
    from dmil_deploy.algo.config import TrainConfig

SKILL_NAMES = ("east", "north", "north-east")
SPEED, LENGTH = 0.08, 30
_DIRECTIONS = np.array([[1.0, 0.0], [0.0, 1.0], [np.sqrt(0.5), np.sqrt(0.5)]])


@dataclass(frozen=True)
class PointTask:
    first: int
    second: int
    threshold: float
    context: tuple[float, float] = (0.0, 0.0)

    @property
    def name(self) -> str:
        return f"{SKILL_NAMES[self.first]}-then-{SKILL_NAMES[self.second]}@{self.threshold:+.2f}"


def skill_action(skill: int, pos: np.ndarray) -> np.ndarray:
    # Constant heading plus a small pull towards the diagonal band, so skills are (mildly) state-dependent.
    return SPEED * _DIRECTIONS[skill] + 0.02 * np.tanh(pos[::-1] - pos)


def progress(skill: int, pos: np.ndarray) -> float:
    return float(pos @ _DIRECTIONS[skill])


def expert_skill(task: PointTask, pos: np.ndarray) -> int:
    return task.first if progress(task.first, pos) < task.threshold else task.second


def rollout_expert(task: PointTask, rng: np.random.Generator, noise: float = 0.0) -> Demo:
    """One demonstration of LENGTH steps from a random start in the south-west corner.

    `noise`: std of Gaussian noise on the recorded actions (an imperfect demonstrator).
    """
    pos = rng.uniform(-1.0, -0.6, 2)
    obs, act, skills = [], [], []
    for _ in range(LENGTH):
        k = expert_skill(task, pos)
        a = skill_action(k, pos)
        obs.append(pos.copy())
        act.append(a + noise * rng.standard_normal(2) if noise else a)
        skills.append(k)
        pos = pos + a
    return Demo(np.array(obs), np.array(act), {"skills": np.array(skills), "task": task.name})


def _tasks(orders: list[tuple[int, int]], thresholds: tuple[float, ...], seed: int) -> list[PointTask]:
    rng = np.random.default_rng(seed)
    return [PointTask(f, s, d, tuple(rng.uniform(-1, 1, 2).round(3))) for f, s in orders for d in thresholds]


def train_tasks() -> list[PointTask]:
    return _tasks([(0, 1), (1, 0), (0, 2), (2, 0), (1, 2)], (-0.5, -0.3, -0.1), seed=1)


def test_tasks() -> list[PointTask]:
    """Held out: an ordering never seen in training, and thresholds and contexts never seen either."""
    return _tasks([(2, 1), (0, 1), (1, 2)], (-0.4, -0.2), seed=2)


def make_dataset(tasks: list[PointTask], demos_per_task: int, seed: int, noise: float = 0.0) -> dict[str, list[Demo]]:
    rng = np.random.default_rng(seed)
    return {t.name: [rollout_expert(t, rng, noise) for _ in range(demos_per_task)] for t in tasks}


def segmentation_agreement(predicted: np.ndarray, true: np.ndarray, num_skills: int) -> float:
    """Fraction of states whose predicted skill matches the true one, under the best relabelling of skills."""
    true_ids = sorted(set(true.tolist()))
    best = 0.0
    for perm in permutations(range(num_skills), len(true_ids)):
        lut = np.full(max(true_ids) + 1, -1)
        lut[true_ids] = perm
        best = max(best, float(np.mean(lut[true] == predicted)))
    return best


def synthetic_config(**overrides) -> TrainConfig:
    """The training configuration this family is meant for (the `synthetic` preset)."""
    from dmil_deploy.algo.config import make_config

    return make_config("synthetic", **overrides)


@dataclass
class FewShotResult:
    task: str
    loss_before: float  # query-set BC loss (normalised actions) of the meta-parameters
    loss_after: float  # ... of the adapted parameters
    agreement: float  # adapted high level vs the true segmentation, best relabelling
    switch_rate: float  # adapted high level, along the query trajectories


def evaluate_few_shot(
    model, norm, cfg, tasks: list[PointTask], shots: int = 1, queries: int = 5, seed: int = 100, noise: float = 0.0
) -> list[FewShotResult]:
    """Adapt on `shots` demonstrations of each task; measure on `queries` fresh ones."""
    from dmil_deploy.algo.dmil import LevelParams, adapt_params, hierarchy_actions, switch_rate
    from dmil_deploy.data.demos import demos_to_batch

    rng = np.random.default_rng(seed)
    theta = LevelParams(*model.split_params())
    results = []
    for task in tasks:
        support = demos_to_batch([rollout_expert(task, rng, noise) for _ in range(shots)], norm)
        query_demos = [rollout_expert(task, rng, noise) for _ in range(queries)]
        query = demos_to_batch(query_demos, norm)
        lam = adapt_params(model, support, cfg.losses, cfg.adapt.steps, cfg.adapt.lr, cfg.adapt_high, cfg.adapt_low)
        valid = query.flat_mask.bool()

        def bc_loss(params, query=query, valid=valid):
            actions, skills = hierarchy_actions(model, params, query.flat_obs)
            return float((actions[valid] - query.flat_act[valid]).pow(2).mean()), skills[valid].numpy()

        before, _ = bc_loss(theta)
        after, skills = bc_loss(lam)
        true = np.concatenate([d.info["skills"] for d in query_demos])
        results.append(
            FewShotResult(
                task.name,
                before,
                after,
                segmentation_agreement(skills, true, cfg.num_skills),
                switch_rate(model, lam.high, query),
            )
        )
    return results


def run_demo(steps: int | None = None, seed: int = 0, demos_per_task: int = 30) -> dict[str, list[FewShotResult]]:
    """`dmil demo`: DMIL against two baselines on held-out synthetic tasks (no simulator; the closed loop on
    simulated arms is `make demo`)."""
    import time

    from dmil_deploy.train.trainer import Trainer

    data = make_dataset(train_tasks(), demos_per_task, seed=seed)
    print(f"synthetic family: {len(data)} training tasks x {demos_per_task} demos, {len(test_tasks())} held-out tasks")
    print(
        "each method: meta-train (or multi-task train), then adapt on ONE demo per held-out task, "
        "measure on 5 fresh demos\n"
    )
    results: dict[str, list[FewShotResult]] = {}
    for variant in ("dmil", "em", "bc"):
        cfg = synthetic_config(variant=variant, seed=seed, **({"steps": steps} if steps else {}))
        start = time.perf_counter()
        trainer = Trainer(cfg, data, progress=True)
        model = trainer.train()
        results[variant] = evaluate_few_shot(model, trainer.norm, cfg, test_tasks(), shots=1)
        print(f"  {variant}: {cfg.steps} steps in {time.perf_counter() - start:.0f} s")
    print(f"\n{'method':<8}{'BC loss, unadapted':>20}{'BC loss, 1-shot':>17}{'segmentation':>14}{'switch rate':>13}")
    for variant, rows in results.items():
        mean = lambda key, rows=rows: float(np.mean([getattr(r, key) for r in rows]))  # noqa: E731
        seg = f"{mean('agreement'):.2f}" if variant != "bc" else "-"
        print(
            f"{variant:<8}{mean('loss_before'):>20.3f}{mean('loss_after'):>17.3f}{seg:>14}{mean('switch_rate'):>13.3f}"
        )
    true_rate = 1 / (LENGTH - 1)
    print(
        f"\nBC loss: MSE of normalised actions on held-out demos. Segmentation: adapted high level vs the true "
        f"sub-skills (best relabelling). True switch rate: {true_rate:.3f} (one switch per trajectory)."
    )
    return results
