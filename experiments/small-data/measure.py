"""How much data does a small dataset need, and which --tasks-per-step fits it? Meta-train DMIL on the synthetic
point-mass family (dmil_deploy/envs/synthetic.py: 15 training tasks, 3 sub-skills) with fewer tasks and fewer
demonstrations per task, at two meta-batch sizes, and measure what a user gets: the query-set action MSE after
adapting from ONE demonstration of each of the family's 6 held-out tasks (5 fresh query demonstrations per task),
beside the same error before adaptation. Two training seeds per cell. The synthetic preset (1000 meta-steps) is
used throughout; nothing else is tuned.

    .venv/bin/python experiments/small-data/measure.py --out experiments/small-data/results.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch
from tqdm import tqdm

from dmil_deploy.envs import synthetic
from dmil_deploy.eval.synthetic import evaluate_few_shot
from dmil_deploy.train.trainer import Trainer

TASKS = (5, 15)  # training tasks (the first N of the family's 15; 5 = one threshold of each skill order)
DEMOS = (3, 30)  # demonstrations per task
TASKS_PER_STEP = (2, 6)  # meta-batch size (the preset's is 6)
SEEDS = (0, 1)


def cell(tasks: int, demos: int, per_step: int, seed: int) -> dict:
    train = synthetic.train_tasks()
    chosen = train[::3][:tasks] if tasks < len(train) else train  # every threshold-0 task first: all 5 orders
    cfg = synthetic.synthetic_config(seed=seed, tasks_per_step=per_step)
    data = synthetic.make_dataset(chosen, demos, seed=seed)
    start = time.perf_counter()
    trainer = Trainer(cfg, data, progress=False)
    trainer.train()
    seconds = time.perf_counter() - start
    results = evaluate_few_shot(trainer.model, trainer.norm, cfg, synthetic.test_tasks(), shots=1, seed=100)
    return {
        "tasks": tasks, "demos_per_task": demos, "tasks_per_step": per_step, "seed": seed,
        "before": float(np.mean([r.loss_before for r in results])),
        "after_1shot": float(np.mean([r.loss_after for r in results])),
        "agreement": float(np.mean([r.agreement for r in results])),
        "train_seconds": round(seconds, 1),
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="result JSON (resumable: finished cells are kept)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    rows = json.loads(out.read_text())["rows"] if out.is_file() else []
    done = {(r["tasks"], r["demos_per_task"], r["tasks_per_step"], r["seed"]) for r in rows}
    grid = [c for c in itertools.product(TASKS, DEMOS, TASKS_PER_STEP, SEEDS) if c not in done]
    for c in tqdm(grid, desc="small-data cells", unit="cell"):
        rows.append(cell(*c))
        out.write_text(json.dumps({"protocol": __doc__.split("\n\n")[0], "rows": rows}, indent=1) + "\n")
    print(f"{'tasks':>5} {'demos':>5} {'per step':>8} {'1-shot MSE (2 seeds)':>22} {'unadapted':>10} {'agreement':>9}")
    for t, d, p in itertools.product(TASKS, DEMOS, TASKS_PER_STEP):
        mine = [r for r in rows if (r["tasks"], r["demos_per_task"], r["tasks_per_step"]) == (t, d, p)]
        after = [r["after_1shot"] for r in mine]
        before, agreement = np.mean([r["before"] for r in mine]), np.mean([r["agreement"] for r in mine])
        print(f"{t:>5} {d:>5} {p:>8} {np.mean(after):>13.4f} +- {np.std(after):.4f} {before:>10.4f} {agreement:>9.2f}")


if __name__ == "__main__":
    main()
