"""Why a Panda policy fails on a nut task: each evaluation episode classified, with the turn the grasp missed.

Rolls a checkpoint's policy out (no adaptation: a single-task BC run of diagnosis.py, beside it) on the first N
evaluation episodes of NutAssemblySquare or NutAssemblyRound and records for each:

    kind               success; "no lift" (the nut never rose 10 cm); "lifted, not placed"
    yaw_err_at_close   the closing-yaw error of the hand to the handle (degrees, mod 180) when the policy first
                       commands the fingers closed: the turn the expert makes before every grasp
    min_xy_miss        the smallest horizontal distance of the nut's centre to its peg while lifted (m)

    .venv/bin/python experiments/panda-diagnosis/failures.py \
        runs/panda9-bc-single/NutAssemblySquare-as-collected-3000 \
        --task NutAssemblySquare --episodes 20 --out failures.json

The checkpoint must be of the layout the adapter produces now (its embodiment version).
"""

from __future__ import annotations

import argparse
import json
import os
from collections import Counter
from pathlib import Path

import numpy as np


def classify(run: str, task: str, episodes: int) -> list[dict]:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from dmil_deploy.deploy.hierarchy_policy import meta_trained_policy
    from dmil_deploy.envs.geometry import quat_xyzw_to_mat, wrap, yaw_of
    from dmil_deploy.envs.robosuite.adapter import RobosuiteAdapter
    from dmil_deploy.envs.rollout import eval_seed
    from dmil_deploy.train.export import bundle_from_checkpoint

    policy = meta_trained_policy(bundle_from_checkpoint(run), "numpy")
    adapter = RobosuiteAdapter(task)
    table_z = adapter.env.table_offset[2]
    rows = []
    for i in range(episodes):
        obs, success = adapter.reset(eval_seed(i)), False
        policy.reset()
        lifted, yaw_err, miss = False, None, None
        for _ in range(adapter.max_steps):
            action, _ = policy.act(obs)
            if action[6] > 0 and yaw_err is None:  # the first close command: how far the hand is from the handle's yaw
                _, quat = adapter.pose(adapter.a_id)
                turn = yaw_of(quat_xyzw_to_mat(quat), 1) - yaw_of(adapter.expert.eef_rot())
                yaw_err = abs(float(np.degrees(wrap(turn, np.pi))))
            obs, success = adapter.step(action)
            pos, _ = adapter.pose(adapter.a_id)
            if pos[2] - table_z > 0.1:
                lifted = True
                d = float(np.linalg.norm((pos - adapter.sim.data.body_xpos[adapter.b_id])[:2]))
                miss = d if miss is None else min(miss, d)
            if success:
                break
        kind = "success" if success else ("lifted, not placed" if lifted else "no lift")
        rows.append({"seed": eval_seed(i), "kind": kind, "yaw_err_at_close": yaw_err, "min_xy_miss": miss})
    adapter.close()
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="a checkpoint directory (single-task BC)")
    p.add_argument("--task", default="NutAssemblySquare", choices=["NutAssemblySquare", "NutAssemblyRound"])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--out", default=None, help="a JSON file for the rows and the summary")
    args = p.parse_args()
    rows = classify(args.run, args.task, args.episodes)
    summary = {}
    for kind, count in sorted(Counter(r["kind"] for r in rows).items()):
        errs = [r["yaw_err_at_close"] for r in rows if r["kind"] == kind and r["yaw_err_at_close"] is not None]
        summary[kind] = {"episodes": count, "median_yaw_err_at_close": float(np.median(errs)) if errs else None}
        print(f"{kind:<20} {count:3d} episodes, median closing-yaw error {summary[kind]['median_yaw_err_at_close']}")
    if args.out:
        out = {"run": args.run, "task": args.task, "episodes": args.episodes, "summary": summary, "rows": rows}
        Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
