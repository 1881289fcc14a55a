"""`dmil heldout`: how well an adapted policy imitates demonstrations it was not adapted on.

Success rates over 20 closed-loop episodes are noisy (one demo draw, compounding errors, a standard error near
0.1 per task). The held-out imitation error is a low-variance companion: for each task and k, adapt on k few-shot
demonstrations (several draws), then measure the action MSE, in normalised action units, on the task's other
few-shot demonstrations. It answers "do 3 demonstrations fit a new task better than 1?" without a simulator.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dmil_deploy.eval.fewshot import SPLIT_OF_HELP, TASKS_HELP
from dmil_deploy.settings import AdaptSettings, adapt_option


@dataclass
class HeldoutConfig:
    """Held-out imitation error of adapted policies."""

    shots: list[int] = field(
        default_factory=lambda: [0, 1, 3], metadata={"help": "k values (0 = the unadapted initialisation)"}
    )
    draws: int = field(default=5, metadata={"help": "demo draws per task and k (draws 0..N-1, as in evaluate)"})
    splits: list[str] = field(
        default_factory=lambda: ["train", "test"], metadata={"help": "which of the suite's task splits to measure"}
    )
    split_of: str | None = field(default=None, metadata={"help": SPLIT_OF_HELP})
    tasks: list[str] = field(default_factory=list, metadata={"help": TASKS_HELP, "commas": False})
    adapt: AdaptSettings = adapt_option("test-time adaptation (left out: the run's own; the seed: the draw)")

    def __post_init__(self) -> None:
        self.adapt = AdaptSettings.of(self.adapt).check()


def action_mse(policy, demos: list, normalizer) -> float:
    """Mean squared error of the policy's actions on the demos' states, in normalised action units."""
    obs = np.concatenate([d.observations for d in demos])
    acts = np.concatenate([d.actions for d in demos])
    predicted, _ = policy.act_batch(obs)
    return float(np.mean((normalizer.norm_act(predicted) - normalizer.norm_act(acts)) ** 2))


def heldout(checkpoint: str | Path, data: str | Path, cfg: HeldoutConfig, progress: bool = True) -> dict:
    from dmil_deploy.data.format import read_fewshot
    from dmil_deploy.deploy.adaptation import adapt
    from dmil_deploy.deploy.hierarchy_policy import meta_trained_policy
    from dmil_deploy.eval.fewshot import choose_demos, few_shot_plan
    from dmil_deploy.train.export import load_policy_source

    manifest, splits, tasks, shots = few_shot_plan(data, cfg.splits, cfg.shots, cfg.split_of, cfg.tasks)
    bundle = load_policy_source(checkpoint)
    rows = []
    for split, task in tqdm(tasks, desc=f"held-out error {Path(checkpoint).name}", unit="task", disable=not progress):
        need = max(shots) + 1  # k to adapt on, one at least to measure
        demos = read_fewshot(data, task, need, f"--shots {max(shots)} (adapt on {max(shots)}, measure on the rest)")
        for k in shots:
            errors = []
            for draw in range(cfg.draws if k else 1):
                chosen = choose_demos(demos, k, draw, task) if k else []
                rest = [d for d in demos if not any(d is c for c in chosen)]
                settings = replace(cfg.adapt, seed=draw if cfg.adapt.seed is None else cfg.adapt.seed)
                # k = 0: unadapted. act_batch runs the batched torch graph whatever the backend
                policy = adapt(bundle, chosen, settings, backend="torch") if k else meta_trained_policy(bundle)
                errors.append(action_mse(policy, rest, bundle.normalizer))
            rows.append({"task": task, "split": split, "k": k, "mse": float(np.mean(errors)), "per_draw": errors})
    summary = {
        f"{split}/{k}-shot": float(np.mean([r["mse"] for r in rows if r["split"] == split and r["k"] == k]))
        for split in splits
        for k in shots
        if any(r["split"] == split for r in rows)
    }
    return {
        "checkpoint": str(checkpoint),
        "variant": bundle.config.variant,
        "train_config": bundle.config.to_dict(),
        "suite": cfg.split_of or manifest.get("suite"),
        "heldout_config": asdict(cfg),
        "summary": summary,
        "per_task": rows,
    }
