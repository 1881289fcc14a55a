"""Success near and far from the demonstration: each cell's episodes (one task, one k, one draw of a result file of
`dmil evaluate`) split at the cell's median `demo_distance` (the episode's object and goal against the nearest
demonstration's, in metres), then pooled over cells.

Usage: .venv/bin/python experiments/one-demo/near_far.py RESULT.json... [--k 1]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def split_cell(episodes: list[dict]) -> tuple[list[bool], list[bool]]:
    """(near, far) successes of one cell: below and above its median distance (an episode at the median goes near
    when the count is odd, so that both halves have the same size or near one more)."""
    ranked = sorted(episodes, key=lambda e: e["demo_distance"])
    half = (len(ranked) + 1) // 2
    return [e["success"] for e in ranked[:half]], [e["success"] for e in ranked[half:]]


def rate(values: list[bool]) -> str:
    if not values:
        return "-"
    p = float(np.mean(values))
    return f"{p:.2f} ± {np.sqrt(p * (1 - p) / len(values)):.2f} (n={len(values)})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", nargs="+", type=Path, help="result files of dmil evaluate")
    parser.add_argument("--k", type=int, default=None, help="only cells of this many shots (default: every k)")
    args = parser.parse_args()
    per_task: dict[tuple[str, int], tuple[list[bool], list[bool]]] = {}
    for path in args.results:
        for row in json.loads(path.read_text())["per_task"]:
            if args.k is not None and row["k"] != args.k:
                continue
            if not row["episodes"] or "demo_distance" not in row["episodes"][0]:
                raise SystemExit(f"{path}: {row['task']} records no demo_distance (evaluated before it was recorded)")
            near, far = split_cell(row["episodes"])
            cell = per_task.setdefault((row["task"], row["k"]), ([], []))
            cell[0].extend(near)
            cell[1].extend(far)
    print(f"{'task':24} {'k':>2}  {'near':24} {'far':24}")
    for (task, k), (near, far) in sorted(per_task.items()):
        print(f"{task:24} {k:>2}  {rate(near):24} {rate(far):24}")
    near = [v for n, _ in per_task.values() for v in n]
    far = [v for _, f in per_task.values() for v in f]
    print(f"{'all':24} {'':>2}  {rate(near):24} {rate(far):24}")


if __name__ == "__main__":
    main()
