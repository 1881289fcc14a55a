"""Measure the FrankaKitchen scripted experts: each sub-task alone, and 4-task sequences (the unseen tasks and the
42 training orders), clean and with the collection's action noise. Prints one table per part.

    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python experiments/kitchen-experts/check.py            # everything
    .venv/bin/python experiments/kitchen-experts/check.py --part sequences --orders named --seeds 3  # a quick look
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dmil_deploy.envs.kitchen.adapter import MAX_STEPS, KitchenAdapter
from dmil_deploy.envs.kitchen.suites import SUBTASKS, suite_tasks
from dmil_deploy.envs.rollout import DEMO_NOISE, ExpertPolicy, run_episode


def run(task: str, seeds: range, noise: float | None) -> tuple[int, list[int], list[str]]:
    """(successes that disturbed nothing else, steps of the successful episodes, a note per failure)."""
    adapter = KitchenAdapter(task)
    wins, steps, notes = 0, [], []
    try:
        for seed in seeds:
            episode = run_episode(adapter, ExpertPolicy(adapter), seed, noise=noise)
            if episode.success:
                steps.append(episode.first_success + 1)
            if episode.demonstrates:
                wins += 1
                continue
            phase = adapter.expert.current.phase_name if adapter.expert.current else "done"
            notes.append(
                f"seed {seed}: {adapter.completed_in_order} in order, {adapter.completed_any_order} any, "
                f"disturbed qpos {adapter.disturbed_objects}; the expert was at {adapter.expert.index}:{phase}"
            )
    finally:
        adapter.close()
    return wins, steps, notes


def report(title: str, tasks: list[str], seeds: range, noises: list[float | None]) -> None:
    print(f"\n{title} (seeds {seeds.start}..{seeds.stop - 1}, at most {MAX_STEPS} steps)")
    header = "".join(f" | {'clean' if n is None else f'noise {n}':>10} {'mean/max':>9}" for n in noises)
    print(f"{'task':<58}{header}")
    totals = {n: [0, 0] for n in noises}
    for task in tasks:
        row = f"{task:<58}"
        for noise in noises:
            wins, steps, notes = run(task, seeds, noise)
            totals[noise][0] += wins
            totals[noise][1] += len(seeds)
            stat = f"{np.mean(steps):.0f}/{max(steps)}" if steps else "-"
            row += f" | {wins:>4}/{len(seeds):<5} {stat:>9}"
            for note in notes:
                row += f"\n      {'clean' if noise is None else 'noisy'} fail {note}"
        print(row, flush=True)
    print("total: " + ", ".join(f"{'clean' if n is None else f'noise {n}'} {w}/{t}" for n, (w, t) in totals.items()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--part", choices=["alone", "sequences", "all"], default="all")
    parser.add_argument("--orders", choices=["named", "all"], default="all")
    parser.add_argument("--alone-seeds", type=int, default=10)
    parser.add_argument("--seeds", type=int, default=5, help="seeds per sequence")
    parser.add_argument("--noise", type=float, default=DEMO_NOISE, help="std of the action noise (0: clean only)")
    args = parser.parse_args()
    noises: list[float | None] = [None] + ([args.noise] if args.noise > 0 else [])
    start = time.perf_counter()
    if args.part in ("alone", "all"):
        report("each sub-task alone, from the start state", list(SUBTASKS), range(args.alone_seeds), noises)
    if args.part in ("sequences", "all"):
        kitchen = suite_tasks("Kitchen")  # the paper's unseen tasks first, then every training order
        orders = kitchen["test"] + (kitchen["train"] if args.orders == "all" else [])
        report("4-task sequences (success: all four in order)", orders, range(args.seeds), noises)
    print(f"\n{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
