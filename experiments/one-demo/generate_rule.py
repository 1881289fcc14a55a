"""The count of generated demonstrations by the rule in README.md: per count (0: the reference), the 1-shot and 3-shot
success on the validation tasks at each training seed (the mean over both draws) and over both seeds, and whether
the count is above the reference at each seed at 1-shot. Reads results/near-far/.

    .venv/bin/python experiments/one-demo/generate_rule.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).with_name("results") / "near-far"
SEEDS = {0: "ml45-dev-reference", 1: "ml45-dev-reference-seed1"}
COUNTS = (0, 4, 6, 8)


def success(name: str, k: int) -> float | None:
    """The mean over both draws of the k-shot success of a result (None: a draw is missing)."""
    rates = []
    for draw in (0, 1):
        path = RESULTS / f"{name}-draw{draw}.json"
        if not path.is_file():
            return None
        rates.append(json.loads(path.read_text())["summary"][f"train/{k}-shot"]["success"])
    return float(np.mean(rates))


def main() -> None:
    table = {(n, s, k): success(f"{SEEDS[s]}{f'-generate{n}' if n else ''}", k) for n in COUNTS for s in SEEDS
             for k in (1, 3)}  # fmt: skip
    print("generated | seed 0: 1-shot / 3-shot | seed 1: 1-shot / 3-shot | both seeds: 1-shot / 3-shot | above at each")
    for n in COUNTS:
        cells = [table[n, s, k] for s in SEEDS for k in (1, 3)]
        if any(c is None for c in cells):
            print(f"{n:9d} | (missing results)")
            continue
        both = [np.mean([table[n, s, k] for s in SEEDS]) for k in (1, 3)]
        above = n > 0 and all(table[n, s, 1] > table[0, s, 1] for s in SEEDS)
        print(f"{n:9d} | {cells[0]:.3f} / {cells[1]:.3f} | {cells[2]:.3f} / {cells[3]:.3f} | "
              f"{both[0]:.3f} / {both[1]:.3f} | {'yes' if above else '-'}")  # fmt: skip


if __name__ == "__main__":
    main()
