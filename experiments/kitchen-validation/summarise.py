"""One line per setting: sub-tasks completed per episode (any order, in order), 1-shot and 3-shot, averaged over
the validation splits and demonstration draws it was evaluated on (how many cells, in brackets), beside each cell.

    .venv/bin/python experiments/kitchen-validation/summarise.py dmil dmil-steps150-lr0.2 dmil-steps500-lr0.2
    .venv/bin/python experiments/kitchen-validation/summarise.py dmil dmil-inner1 \
        --splits Kitchen-Val-BottomBurner Kitchen-Val-LightSwitch
    .venv/bin/python experiments/kitchen-validation/summarise.py dmil+dmil-seed1   # pooled: both training seeds
    .venv/bin/python experiments/kitchen-validation/summarise.py dmil --splits Kitchen-Val-Orders

A setting "A+B" pools the cells of A and B (e.g. one setting's two training seeds) into one row; the last column
is the mean of its 1-shot and 3-shot any-order counts (the schedule rule in README.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from dmil_deploy.envs.kitchen.suites import ORDERS_VALIDATION_SUITE, VALIDATION_SUITES

RESULTS = Path(__file__).with_name("results")
MEASURES = ("completed_any_order", "completed_in_order")


def cells(setting: str, splits: list[str]) -> dict[tuple[str, int], list[float]]:
    """(measure, k) -> the task means of every (split, draw) result file of this setting ("A+B": of A's and B's)."""
    out: dict[tuple[str, int], list[float]] = {}
    for split, one in ((sp, se) for se in setting.split("+") for sp in splits):
        for draw in (0, 1):
            path = RESULTS / f"{split}-{one}-draw{draw}.json"
            if not path.is_file():
                continue
            for row in json.loads(path.read_text())["per_task"]:
                for measure in MEASURES:
                    out.setdefault((measure, row["k"]), []).append(float(row["score"][measure]))
                done = [e["score"]["completed_in_order"] >= 4 for e in row["episodes"]]
                out.setdefault(("all_four_in_order", row["k"]), []).extend(map(float, done))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("settings", nargs="+", help="run-name suffixes after the split, e.g. dmil, dmil-inner1")
    parser.add_argument("--splits", nargs="+", default=list(VALIDATION_SUITES),
                        choices=[*VALIDATION_SUITES, ORDERS_VALIDATION_SUITE],
                        help="only these validation splits (to compare settings on the same cells)")  # fmt: skip
    args = parser.parse_args()
    print("| setting | any order 1-shot / 3-shot | in order 1-shot / 3-shot | all four in order 1-shot / 3-shot "
          "(episodes) | cells | any order, 1- and 3-shot mean |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for setting in args.settings:
        found = cells(setting, args.splits)
        if not found:
            print(f"| {setting} | no result files | | | | |")
            continue
        mean = {key: float(np.mean(v)) for key, v in found.items()}
        parts = [f"{mean.get((m, 1), float('nan')):.3f} / {mean.get((m, 3), float('nan')):.3f}" for m in MEASURES]
        rule = (mean.get((MEASURES[0], 1), float("nan")) + mean.get((MEASURES[0], 3), float("nan"))) / 2
        four = " / ".join(f"{int(sum(found.get(('all_four_in_order', k), [])))} of "
                          f"{len(found.get(('all_four_in_order', k), []))}" for k in (1, 3))  # fmt: skip
        print(f"| {setting} | {parts[0]} | {parts[1]} | {four} | {len(found[(MEASURES[0], 1)])} | {rule:.4f} |")


if __name__ == "__main__":
    main()
