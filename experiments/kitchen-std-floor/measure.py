"""Why the franka-kitchen embodiment floors the normaliser's std (docs/results/kitchen.md): for each split, the
observation dimensions where its unseen task's few-shot demonstrations leave the observation limits (training
range +- 10 stds) fitted on the split's training orders, with the default floor and with the embodiment's; and the
stds of the object dimensions over all training orders.

    .venv/bin/python experiments/kitchen-std-floor/measure.py --data data/Kitchen
"""

from __future__ import annotations

import argparse

import numpy as np

from dmil_deploy.data.demos import Normalizer
from dmil_deploy.data.format import load_split, read_manifest
from dmil_deploy.deploy.bundle import obs_limits_of
from dmil_deploy.embodiments import FRANKA_KITCHEN
from dmil_deploy.envs.kitchen.suites import SUITES
from dmil_deploy.envs.registry import task_split


def observations(demos) -> np.ndarray:
    return np.concatenate([d.observations for d in demos])


def outside(train, test: np.ndarray, min_obs_std) -> list[str]:
    """The names of the dimensions where `test` leaves the limits fitted on `train`."""
    obs = observations(train)
    bounds = {"low": obs.min(0), "high": obs.max(0)}
    lim = obs_limits_of(bounds, Normalizer.fit(train, min_obs_std=min_obs_std))
    out = ((test < np.array(lim["low"])) | (test > np.array(lim["high"]))).any(0)
    return [FRANKA_KITCHEN.obs_names[j] for j in np.flatnonzero(out)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="data/Kitchen")
    args = p.parse_args()
    manifest = read_manifest(args.data)
    for suite in SUITES:
        split = task_split(manifest, suite)
        train = [d for demos in load_split(args.data, "train", split["train"]).values() for d in demos]
        test = observations(load_split(args.data, "fewshot", split["test"])[split["test"][0]])
        floored = outside(train, test, FRANKA_KITCHEN.min_obs_std())
        print(f"{suite}: outside with the default floor {outside(train, test, None)}; with the embodiment's {floored}")
    every = load_split(args.data, "train", manifest["split"]["train"]).values()
    obs = observations([d for demos in every for d in demos])
    for key in ("object_qpos", "object_qvel"):
        std = obs[:, FRANKA_KITCHEN.slices[key]].std(0)
        moving = std[std > 0.02]
        print(f"{key}: std over all training orders where it moves (> 0.02): {moving.min():.3f}-{moving.max():.3f}")


if __name__ == "__main__":
    main()
