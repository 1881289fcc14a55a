"""Choose a run's test-time schedule from its sweep on the validation tasks (`schedule.sh`), by the rule fixed
before the sweep: the highest mean of the 1-shot and 3-shot success, each the mean over the validation tasks and
both demonstration draws. Prints every schedule's cells, then the chosen STEPS:LR on the last line (so a script
can take it with `tail -1`).

    .venv/bin/python experiments/one-demo/choose_schedule.py ml45-bc
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).with_name("results")


def result_files(run: str) -> list[Path]:
    """The run's validation results: at the recipe's schedule (results/, from run.sh) and swept (results/schedule/)."""
    exact = re.compile(rf"^{re.escape(run)}(-steps\d+-lr[0-9.e-]+)?-draw[01]\.json$")
    paths = [*RESULTS.glob(f"{run}-draw*.json"), *(RESULTS / "schedule").glob(f"{run}-steps*-draw*.json")]
    return sorted(p for p in paths if exact.match(p.name))


def sweep(run: str) -> dict[tuple[int, float], dict[int, float]]:
    """(steps, lr) -> {k: success over the validation tasks and both draws} of every finished schedule (the
    schedule and the draw as each result file records them)."""
    by_schedule: dict[tuple[int, float], dict[int, dict]] = {}
    for path in result_files(run):
        result = json.loads(path.read_text())
        done = result["per_task"][0]["adaptation"]
        draws = by_schedule.setdefault((int(done["steps"]), float(done["lr"])), {})
        draws[int(result["eval_config"].get("draw", 0))] = result
    out: dict[tuple[int, float], dict[int, float]] = {}
    for schedule, draws in by_schedule.items():
        if sorted(draws) != [0, 1]:
            continue  # a draw missing: not comparable with the others
        rows = [row for r in draws.values() for row in r["per_task"]]
        out[schedule] = {k: float(np.mean([row["success"] for row in rows if row["k"] == k])) for k in (1, 3)}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="the run's name in results/ and results/schedule/ (e.g. ml45-bc)")
    args = parser.parse_args()
    cells = sweep(args.run)
    if not cells:
        raise SystemExit(f"no finished schedule of {args.run!r} in {RESULTS} (run run.sh and schedule.sh first)")
    print("| steps, lr | 1-shot | 3-shot | mean |\n|---|---|---|---|")
    for (steps, lr), c in sorted(cells.items()):
        print(f"| {steps}, {lr:g} | {c[1]:.3f} | {c[3]:.3f} | {(c[1] + c[3]) / 2:.4f} |")
    steps, lr = max(cells, key=lambda s: (cells[s][1] + cells[s][3]) / 2)
    print(f"{steps}:{lr:g}")


if __name__ == "__main__":
    main()
