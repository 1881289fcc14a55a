"""A closer look at a Kitchen run on one task (not a result file): for the unadapted policy and after 1-shot
adaptation, the action error on another few-shot demonstration of the task, and a few closed-loop episodes with
their sub-task counts, the sub-skills used and where the hand ends relative to the first sub-task's handle.

    OMP_NUM_THREADS=1 .venv/bin/python experiments/kitchen-probe/probe.py runs/kitchen/Kitchen-Microwave-dmil \
        microwave,bottom-burner,light-switch,slide-cabinet --episodes 2
"""

from __future__ import annotations

import argparse

import numpy as np

from dmil_deploy.data.format import read_task_file
from dmil_deploy.deploy.adaptation import adapt
from dmil_deploy.deploy.hierarchy_policy import meta_trained_policy
from dmil_deploy.envs.kitchen.adapter import KitchenAdapter
from dmil_deploy.envs.rollout import eval_seed, run_episode
from dmil_deploy.train.export import bundle_from_checkpoint

HANDLE_SITE = {"microwave": "microhandle_site", "kettle": "kettle_site", "top burner": "knob4_site"}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("task")
    p.add_argument("--data", default="data/Kitchen")
    p.add_argument("--episodes", type=int, default=3)
    args = p.parse_args()
    bundle = bundle_from_checkpoint(args.checkpoint)
    demos = read_task_file(f"{args.data}/fewshot/{args.task}.npz")
    adapter = KitchenAdapter(args.task)
    model, data = adapter.kitchen.model, adapter.kitchen.data
    site = HANDLE_SITE.get(adapter.subtasks[0])
    for name, policy in (("unadapted", meta_trained_policy(bundle)), ("1-shot", adapt(bundle, demos[:1]))):
        held_out = demos[1]
        predicted, _ = policy.act_batch(held_out.observations)
        norm = bundle.normalizer.norm_act
        mse = float(np.mean((norm(predicted) - norm(held_out.actions)) ** 2))
        print(f"{name}: action MSE on another demonstration {mse:.3f} (normalised)")
        for e in range(args.episodes):
            episode = run_episode(adapter, policy, eval_seed(e))
            line = f"  episode {e}: {episode.score}, sub-skills used {np.bincount(episode.skills).tolist()}"
            if site:
                gap = np.linalg.norm(adapter.arm.pose()[0] - data.site_xpos[model.site(site).id])
                line += f", hand to the {adapter.subtasks[0]} handle at the end {gap:.2f} m"
            print(line, flush=True)
    adapter.close()


if __name__ == "__main__":
    main()
