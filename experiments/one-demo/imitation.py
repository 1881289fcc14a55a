"""Per-task failure analysis on the validation tasks: does a 1-shot policy fail because it cannot imitate the
demonstration it adapted on, or because what it learned from that one demonstration does not carry to the
evaluation episodes' positions? For each validation task and demonstration draw (the draws `dmil evaluate` uses),
adapt on the drawn demonstration as the evaluation does, then measure, in normalised action units:
  - support MSE: the adapted policy's actions on the demonstration's own states (can it imitate it at all?),
  - first-steps MSE: the same on its first 20 states (the reach, where a wrong start compounds),
  - held-out MSE: on the task's other few-shot demonstrations (other positions),
and put the closed-loop success of the same run, task and draw from its result file beside them.

    .venv/bin/python experiments/one-demo/imitation.py runs/one-demo/ml45-dev-reference \
        experiments/one-demo/results/ml45-dev-reference --suite ML45 --out results/imitation/ml45-dev-reference.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from dmil_deploy.data.format import read_fewshot
from dmil_deploy.deploy.adaptation import AdaptSettings, adapt
from dmil_deploy.eval.fewshot import choose_demos
from dmil_deploy.eval.heldout import action_mse
from dmil_deploy.train.export import load_policy_source

FIRST = 20


def validation_tasks(suite: str) -> list[str]:
    """The tasks of experiments/one-demo/validation.sh (one list for every script of the study)."""
    script = Path(__file__).with_name("validation.sh")
    out = subprocess.run(["bash", "-c", f'source "{script}"; echo ${{VALIDATION[{suite}]}}'], capture_output=True,
                         text=True, check=True)  # fmt: skip
    return out.stdout.split()


def success_of(results: str, draw: int) -> dict[str, float]:
    data = json.loads(Path(f"{results}-draw{draw}.json").read_text())
    return {r["task"]: r["success"] for r in data["per_task"] if r["k"] == 1}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="a trained development run (checkpoint) or a bundle")
    parser.add_argument("results", help="its validation result files' prefix (…-draw0.json, …-draw1.json)")
    parser.add_argument("--suite", required=True, choices=["ML10", "ML45"])
    parser.add_argument("--out", required=True, help="result JSON")
    args = parser.parse_args()
    bundle = load_policy_source(args.run)
    rows = []
    for draw in (0, 1):
        success = success_of(args.results, draw)
        for task in validation_tasks(args.suite):
            demos = read_fewshot(f"data/{args.suite}", task, 2)
            (support,) = choose_demos(demos, 1, draw, task)
            rest = [d for d in demos if d is not support]
            policy = adapt(bundle, [support], AdaptSettings(seed=draw), backend="torch")
            first = type(support)(support.observations[:FIRST], support.actions[:FIRST])
            rows.append({
                "task": task, "draw": draw, "success_1shot": success[task],
                "support_mse": action_mse(policy, [support], bundle.normalizer),
                "first_steps_mse": action_mse(policy, [first], bundle.normalizer),
                "heldout_mse": action_mse(policy, rest, bundle.normalizer),
                "demo_seed": support.info.get("seed"), "demo_steps": len(support),
            })  # fmt: skip
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"run": args.run, "protocol": __doc__.split("\n\n")[0], "rows": rows}, indent=1) + "\n")
    print(f"{'task':<20} {'draw':>4} {'success':>7} {'support':>8} {'first 20':>8} {'held-out':>8}")
    for r in rows:
        print(f"{r['task']:<20} {r['draw']:>4} {r['success_1shot']:>7.2f} {r['support_mse']:>8.3f} "
              f"{r['first_steps_mse']:>8.3f} {r['heldout_mse']:>8.3f}")  # fmt: skip
    s, h = np.array([r["success_1shot"] for r in rows]), np.array([r["heldout_mse"] for r in rows])
    corr = np.corrcoef(s, h)[0, 1]
    print(f"correlation of 1-shot success with held-out MSE over the {len(rows)} (task, draw): {corr:.2f}")


if __name__ == "__main__":
    main()
