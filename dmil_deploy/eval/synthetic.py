"""The synthetic demonstration (`dmil demo`): DMIL and two baselines meta-trained on the synthetic point-mass
family (`envs.synthetic`), adapted from one demonstration of each held-out task, and measured where the family
knows the truth: the query-set behaviour-cloning loss before and after adaptation, and how well the adapted high
level recovers the true segmentation."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import permutations

import numpy as np

from dmil_deploy.envs.synthetic import (
    LENGTH,
    PointTask,
    make_dataset,
    rollout_expert,
    synthetic_config,
    test_tasks,
    train_tasks,
)


def segmentation_agreement(predicted: np.ndarray, true: np.ndarray, num_skills: int) -> float:
    """Fraction of states whose predicted skill matches the true one, under the best relabelling of skills."""
    true_ids = sorted(set(true.tolist()))
    best = 0.0
    for perm in permutations(range(num_skills), len(true_ids)):
        lut = np.full(max(true_ids) + 1, -1)
        lut[true_ids] = perm
        best = max(best, float(np.mean(lut[true] == predicted)))
    return best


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
