"""How many ordinary expert demonstrations each shipped bundle's observation limits refuse (docs/bundle.md).

For every task of a bundle's suite (its training tasks and its held-out ones), `--demos` expert demonstrations
recorded as a user would (the project's scripted expert, the documented action noise): the first demonstration
of each few-shot seed block from `--first-block` on (blocks 30 and up: no other command uses them). Each is
checked as `POST /adapt` checks it. Prints, per bundle and task: the refusals and the dimensions they name; and,
per observation slot, how far the training tasks' demonstrations leave the training range (in the slot's units
and in training stds), which is what the rule for the limits is set on. Demonstrations are cached under
`--cache` (generated data: not committed).

    .venv/bin/python experiments/obs-limits/refusals.py                      # every shipped bundle
    .venv/bin/python experiments/obs-limits/refusals.py --bundle bundles/panda --demos 30
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from dmil_deploy.data.format import read_task_file, write_task_file
from dmil_deploy.deploy.adaptation import check_obs_range
from dmil_deploy.deploy.bundle import Bundle, load_bundle
from dmil_deploy.settings import InputError

ROOT = Path(__file__).resolve().parents[2]
BUNDLES = ["metaworld-ml45", "metaworld-ml10", "panda", "kitchen"]


def collect(job: tuple[str, str, int, int, str]) -> str:
    """The first expert demonstration of each of `count` few-shot seed blocks from `first`, cached."""
    from dmil_deploy.envs.registry import simulator
    from dmil_deploy.envs.rollout import fewshot_demos

    env, task, first, count, cache = job
    path = Path(cache) / env / f"{task.replace(' ', '_')}-{first}-{count}.npz"
    if not path.exists():
        adapter = simulator(env).make_adapter(task)
        demos = [fewshot_demos(adapter, 1, block)[0] for block in range(first, first + count)]
        adapter.close()
        write_task_file(path, demos)
    return str(path)


def suite_of(bundle: Bundle) -> tuple[str, dict[str, list[str]]]:
    from dmil_deploy.envs.registry import SIMULATORS, simulator

    embodiment = bundle.spec["embodiment"].partition("/")[0]
    env = next(s.name for s in SIMULATORS.values() if s.embodiment == embodiment)
    return env, simulator(env).suite_tasks(bundle.spec["provenance"]["suite"])


def refusal(bundle: Bundle, obs: np.ndarray) -> str | None:
    try:
        check_obs_range(bundle, obs, "demo")
    except InputError as err:
        return err.detail
    return None


def excess_by_slot(bundle: Bundle, demos) -> dict[str, tuple[float, float]]:
    """Per slot: the farthest the demonstrations leave the training range, in the slot's units and in stds."""
    low, high = (np.asarray(bundle.spec["obs_bounds"][k], np.float64) for k in ("low", "high"))
    obs = np.concatenate([d.observations for d in demos]).astype(np.float64)
    out = np.maximum(np.maximum(obs - high, low - obs), 0.0).max(0)
    stds = out / bundle.normalizer.obs_std.astype(np.float64)
    rows, start = {}, 0
    for slot in bundle.spec["obs_keys"]:
        part = slice(start, start + int(slot["dim"]))
        rows[slot["key"]] = (float(out[part].max()), float(stds[part].max()))
        start = part.stop
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", nargs="+", default=[str(ROOT / "bundles" / b) for b in BUNDLES])
    p.add_argument("--demos", type=int, default=30, help="demonstrations per task (one per seed block)")
    p.add_argument("--first-block", type=int, default=30, help="the first few-shot seed block")
    p.add_argument("--cache", default=str(ROOT / "data" / "obs-limits"))
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--json", help="also write the table here")
    args = p.parse_args()
    table = []
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for path in args.bundle:
            bundle = load_bundle(path)
            env, split = suite_of(bundle)
            roles = {t: "training" for t in split["train"]} | {t: "held-out" for t in split["test"]}
            jobs = [(env, t, args.first_block, args.demos, args.cache) for t in roles]
            files = dict(zip(roles, pool.map(collect, jobs), strict=True))
            refused = {"training": [0, 0], "held-out": [0, 0]}
            print(f"\n{bundle.name} ({bundle.spec['embodiment']}):")
            train_demos = []
            for task, role in roles.items():
                demos = read_task_file(files[task])
                if role == "training":
                    train_demos += demos
                why = [r for r in (refusal(bundle, d.observations) for d in demos) if r]
                refused[role][0] += len(why)
                refused[role][1] += len(demos)
                table.append({"bundle": bundle.name, "task": task, "role": role, "demos": len(demos),
                              "refused": len(why), "first_refusal": why[0] if why else None})  # fmt: skip
                if why:
                    print(f"  {role:9s} {task:40s} {len(why):3d} of {len(demos)} refused: {why[0][:160]}")
            for role, (n, total) in refused.items():
                print(f"  {role:9s} refused {n} of {total} ({n / max(total, 1):.1%})")
            print("  training demos outside the training range, per slot (units, stds):")
            for slot, (units, stds) in excess_by_slot(bundle, train_demos).items():
                if units > 0:
                    print(f"    {slot:24s} {units:9.4f} {stds:8.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=1) + "\n")


if __name__ == "__main__":
    main()
