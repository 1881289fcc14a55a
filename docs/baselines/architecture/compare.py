"""Compare a rerun of commands.sh with the recorded baseline: the loss curve row by row, every evaluation
episode's outcome, first-success step and adaptation losses, and the server trace (the adaptation report and every
act reply's action bytes, version and skill). Exit 1 on any difference.

    OUT=/tmp/rerun docs/baselines/architecture/commands.sh && python docs/baselines/architecture/compare.py /tmp/rerun
"""

import csv
import json
import sys
from pathlib import Path

HERE = Path(__file__).parent


def episodes(path: Path) -> dict:
    result = json.loads(path.read_text())
    return {
        (r["task"], r["k"]): (
            [(e["seed"], e["success"], e["first_success"], e["steps"]) for e in r["episodes"]],
            {k: r["adaptation"][k] for k in ("high_loss_after", "low_loss_after", "demo_digest", "skill_usage")},
        )
        for r in result["per_task"]
    }


def main() -> int:
    other = Path(sys.argv[1])
    base_curve = list(csv.DictReader((HERE / "train_log.csv").open()))
    new_curve = list(csv.DictReader((other / "train_log.csv").open()))
    curve_same = base_curve == new_curve
    base, new = episodes(HERE / "eval.json"), episodes(other / "eval.json")
    differ = [key for key in base if base[key] != new.get(key)]
    n = sum(len(v[0]) for v in base.values())
    print(f"loss curve: {len(base_curve)} rows, {'identical' if curve_same else 'DIFFERENT'}")
    print(f"evaluation: {len(base)} (task, k) cells, {n} episodes; cells that differ: {differ or 'none'}")
    same_trace = True
    if (HERE / "server_trace.json").is_file():  # the server path: one POST /adapt, then act replies
        base_trace, new_trace = (json.loads((d / "server_trace.json").read_text()) for d in (HERE, other))
        same_trace = base_trace == new_trace
        verdict = "identical" if same_trace else "DIFFERENT"
        print(f"server trace: the adaptation report and {len(base_trace['acts'])} act replies, {verdict}")
    return 0 if curve_same and same_trace and not differ and set(base) == set(new) else 1


if __name__ == "__main__":
    sys.exit(main())
