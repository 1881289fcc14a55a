"""The count of generated demonstrations (or of retrieved segments) by the rules in README.md: per count (0: the
reference), the 1-shot and 3-shot success on the validation tasks at each training seed (the mean over both draws)
and over both seeds, and whether the count is above the reference at each seed at 1-shot. Reads results/near-far/.

    .venv/bin/python experiments/one-demo/generate_rule.py                          # generated: 4, 6, 8
    .venv/bin/python experiments/one-demo/generate_rule.py --lever retrieve 8 16    # retrieved segments
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).with_name("results") / "near-far"
SEEDS = {0: "ml45-dev-reference", 1: "ml45-dev-reference-seed1"}
COUNTS = (4, 6, 8)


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
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--lever", choices=["generate", "retrieve"], default="generate", help="the results' suffix")
    parser.add_argument("counts", type=int, nargs="*", default=list(COUNTS), help="the counts (default: 4 6 8)")
    args = parser.parse_args()
    counts = [0, *args.counts]
    table = {(n, s, k): success(f"{SEEDS[s]}{f'-{args.lever}{n}' if n else ''}", k) for n in counts for s in SEEDS
             for k in (1, 3)}  # fmt: skip
    print(f"{args.lever:>9} | seed 0: 1-shot / 3-shot | seed 1: 1-shot / 3-shot | both seeds: 1-shot / 3-shot | "
          "above at each")  # fmt: skip
    for n in counts:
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
