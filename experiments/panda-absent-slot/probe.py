"""A post-hoc probe of one hypothesis, on a held-out task (nothing is chosen or shipped from it): DMIL fails Lift
from one demonstration because Lift has no object B, so its B slot is zeros, far outside the training range of B
(every training task has a B: a cube, a quadrant, a door, a peg).

It fills Lift's B slot with object A's values (the same slot values an adapter would produce with B := A), in the
few-shot demonstrations and in the rollouts, adapts the checkpoint with the evaluation's own demo choice and
schedule, and reports success over the first N evaluation episodes, beside the same without the change.

    .venv/bin/python experiments/panda-absent-slot/probe.py runs/panda9-dmil --data data/Panda9 --out probe.json

Its results (docs/results/panda-probes/lift-absent-slot-*.json) were measured on panda-robosuite/3, at commit
7b734de. From panda-robosuite/4 the layout itself repeats object A in an absent B's slots, so on present data both
arms of the probe see the same observations.
"""

from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from dmil_deploy.embodiments import PANDA_ROBOSUITE

S = PANDA_ROBOSUITE.slices
PAIRS = [(S[f"object_a_{k}"], S[f"object_b_{k}"]) for k in ("pos", "quat", "to_eef_pos", "rot_in_eef")]


def b_from_a(obs: np.ndarray) -> np.ndarray:
    out = np.array(obs, copy=True)
    for a, b in PAIRS:
        out[..., b] = out[..., a]
    return out


def probe(job: tuple) -> dict:
    run, data, task, k, draw, episodes, fill = job
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ.setdefault("MUJOCO_GL", "egl")
    from dmil_deploy.data.demos import Demo
    from dmil_deploy.data.format import read_task_file
    from dmil_deploy.deploy.adaptation import adapt
    from dmil_deploy.envs.robosuite.adapter import RobosuiteAdapter
    from dmil_deploy.envs.rollout import eval_seed, run_episode
    from dmil_deploy.eval.fewshot import choose_demos
    from dmil_deploy.settings import AdaptSettings
    from dmil_deploy.train.export import bundle_from_checkpoint

    class FilledAdapter(RobosuiteAdapter):
        def _obs(self) -> np.ndarray:
            obs = super()._obs()
            return b_from_a(obs) if fill else obs

    demos = choose_demos(read_task_file(Path(data) / "fewshot" / f"{task}.npz"), k, draw, task)
    if fill:
        demos = [Demo(b_from_a(d.observations), d.actions, d.info) for d in demos]
    policy = adapt(bundle_from_checkpoint(run), demos, replace(AdaptSettings(), seed=draw), backend="numpy")
    adapter = FilledAdapter(task)
    rows = [run_episode(adapter, policy, eval_seed(i)) for i in range(episodes)]
    adapter.close()
    report = policy.report.to_dict()
    return {
        "task": task, "k": k, "draw": draw, "b_filled_with_a": fill,
        "success": float(np.mean([e.success for e in rows])),
        "high_loss_before": report["high_loss_before"], "outside_training_range": report["outside_training_range"],
    }  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="a Panda9 checkpoint")
    p.add_argument("--data", default="data/Panda9")
    p.add_argument("--task", default="Lift")
    p.add_argument("--draws", default="0,1,2")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", required=True)
    args = p.parse_args()
    draws = [int(d) for d in args.draws.split(",")]
    jobs = [(args.run, args.data, args.task, 1, d, args.episodes, fill) for fill in (False, True) for d in draws]
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(probe, jobs))
    for r in rows:
        print(f"{r['task']} 1-shot draw {r['draw']} B {'= A' if r['b_filled_with_a'] else 'zeros'}: success "
              f"{r['success']:.2f}, high-level loss before {r['high_loss_before']:.2f}, outside the training range "
              f"{r['outside_training_range']}")  # fmt: skip
    Path(args.out).write_text(json.dumps({"run": args.run, "episodes": args.episodes, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
