"""The measurements behind the observation limits and the adaptation safeguards (docs/bundle.md).

For a bundle and the collected suite it was trained on, by task role (the bundle's training tasks, and the others):
- how far the few-shot demonstrations go outside the training range (`obs_bounds`), in training stds;
- over every few-shot draw that `dmil evaluate` / `dmil heldout` use (k = 1, 3; draws 0-4), the largest gradient
  norm of a test-time step and the largest after/before ratio of the sub-skills' loss;
- demonstrations at the edge of the observation limits, adapted with and without the gradient bound.

    .venv/bin/python experiments/adaptation-safety/measure.py bundles/metaworld-ml10 data/ML10
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

import dmil_deploy.algo.dmil as dmil
from dmil_deploy.data.format import load_split
from dmil_deploy.deploy.adaptation import MAX_GRAD_NORM, adapt
from dmil_deploy.deploy.bundle import load_bundle
from dmil_deploy.eval.fewshot import choose_demos
from dmil_deploy.settings import AdaptSettings, InputError


def excess_std(bundle, obs: np.ndarray) -> float:
    low, high = (np.asarray(bundle.spec["obs_bounds"][k], np.float64) for k in ("low", "high"))
    out = np.maximum(np.maximum(obs - high, low - obs), 0.0) / bundle.normalizer.obs_std.astype(np.float64)
    return float(out.max())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("bundle")
    p.add_argument("data")
    p.add_argument("--draws", type=int, default=5)
    p.add_argument("--edge-demos", type=int, default=6)
    args = p.parse_args()
    torch.set_num_threads(1)
    bundle = load_bundle(args.bundle)
    train = set(bundle.spec["provenance"]["tasks"])
    norms: list[float] = []
    clip = dmil.clip_grads

    def recording(grads, max_norm):  # wraps the library's bound to see every step's norm
        norms.append(float(torch.sqrt(sum(g.double().pow(2).sum() for g in grads if g is not None))))
        return clip(grads, max_norm)

    dmil.clip_grads = recording
    rows = {"train": [0.0, 0.0, 0.0, ""], "other": [0.0, 0.0, 0.0, ""]}
    for task, demos in sorted(load_split(args.data, "fewshot").items()):
        row = rows["train" if task in train else "other"]
        row[0] = max(row[0], excess_std(bundle, np.concatenate([d.observations for d in demos])))
        for k in (1, 3):
            for draw in range(args.draws):
                norms.clear()
                policy = adapt(bundle, choose_demos(demos, k, draw, task), AdaptSettings(seed=draw), backend="numpy")
                if max(norms) > row[1]:
                    row[1], row[3] = max(norms), f"{task} k={k} draw={draw}"
                row[2] = max(row[2], policy.report.low_loss_after / max(policy.report.low_loss_before, 1e-12))
    print(f"{bundle.name}: few-shot demonstrations, {args.draws} draws of k = 1 and 3 per task")
    print(f"{'tasks':8s} {'max std outside':>16s} {'max grad norm':>14s} {'max loss ratio':>15s}  (where)")
    for role, (excess, norm, ratio, where) in rows.items():
        print(f"{role:8s} {excess:16.2f} {norm:14.2f} {ratio:15.3f}  ({where})")

    lim, rng = bundle.limits, np.random.default_rng(0)
    edge = []  # uniform within the limits; every value at the upper limit; each value at one limit or the other
    for i in range(args.edge_demos):
        shape = (80, bundle.obs_dim)
        kind = i % 3
        obs = [rng.uniform(lim.obs_low, lim.obs_high, shape), np.tile(lim.obs_high, (80, 1)),
               np.where(rng.random(shape) < 0.5, lim.obs_low, lim.obs_high)][kind]  # fmt: skip
        edge.append((obs.astype(np.float32), rng.uniform(bundle.act_low, bundle.act_high, (80, bundle.act_dim))))
    print(f"\n{len(edge)} demonstrations at the edge of the observation limits, default lr and steps:")
    for bound in (float("inf"), MAX_GRAD_NORM, 2 * MAX_GRAD_NORM, 4 * MAX_GRAD_NORM):
        bundle.spec["adaptation"]["max_grad_norm"] = bound
        outcomes = []
        for obs, act in edge:
            try:
                adapt(bundle, [(obs, act.astype(np.float32))])
                outcomes.append("ok")
            except InputError as err:
                outcomes.append(err.code)
        print(f"  gradient bound {bound:g}: {outcomes.count('ok')} adapted, {len(edge) - outcomes.count('ok')} refused")
    bundle.spec["adaptation"].pop("max_grad_norm")


if __name__ == "__main__":
    main()
