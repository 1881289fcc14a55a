"""Where each Kitchen episode stops, against the split's untouched object: of a result file's episodes, how many
complete the sub-tasks before it (in order), it, and anything after it (in order, or out of order).

Reads only the result files' per-episode counts (sub-tasks completed in order and in any order), so an episode
"reaches" the untouched object at position p (0-based) when its in-order count is above p; sub-tasks counted in any
order beyond the in-order ones were done out of order.

Usage: .venv/bin/python experiments/kitchen/where_episodes_stop.py RESULT.json|DIR [...]
"""

from __future__ import annotations

import argparse

from dmil_deploy.eval.report import KITCHEN_SPLITS, load_results


def untouched_position(result: dict) -> int:
    """Where the result's split puts its untouched object in the unseen order (0-based)."""
    split = KITCHEN_SPLITS[result["suite"]]
    return split.order.index(split.excluded)


def stops(result: dict) -> list[dict]:
    """One row per k: episodes, and how many reached / completed / went past the untouched object."""
    p = untouched_position(result)
    rows = []
    for row in result["per_task"]:
        in_order = [int(e["score"]["completed_in_order"]) for e in row["episodes"]]
        any_order = [int(e["score"]["completed_any_order"]) for e in row["episodes"]]
        rows.append({
            "k": row["k"],
            "episodes": len(in_order),
            "before it, all in order": sum(n >= p for n in in_order),
            "it, in order": sum(n > p for n in in_order),
            "something after it, in order": sum(n > p + 1 for n in in_order),
            "some out of order": sum(a > n for a, n in zip(any_order, in_order, strict=True)),
        })  # fmt: skip
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", nargs="+", help="Kitchen result files or folders of them")
    args = parser.parse_args()
    results = [r for r in load_results(args.results) if r["suite"] in KITCHEN_SPLITS]
    if not results:
        parser.error("no Kitchen result among the given files")
    columns = list(stops(results[0])[0])
    print("| result | untouched object (position) | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 2) + "|")
    for r in results:
        split = KITCHEN_SPLITS[r["suite"]]
        where = f"{split.excluded} ({untouched_position(r) + 1} of {len(split.order)})"
        for row in stops(r):
            print(f"| {r['file'].removesuffix('.json')} | {where} | " + " | ".join(str(v) for v in row.values()) + " |")


if __name__ == "__main__":
    main()
