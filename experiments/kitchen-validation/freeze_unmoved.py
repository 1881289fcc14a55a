"""A copy of a Kitchen run whose networks see the observation dimensions its training never moved as constant.

The question (experiments/kitchen-validation/README.md): after the untouched object moves, the adapted policy's
error grows stage by stage, and its readings lie far outside what the split's training saw. If those readings are
what derails it, a policy that cannot see them should keep going. The copy keeps the run's weights and sets the
normaliser's std of every dimension whose std over the split's training demonstrations is below `--moved` (sensor
noise; the untouched object's joints) to 1e6, so the networks get ~0 there, as they did in training (the floored
std made the noise at most 0.01 in normalised units). The observation limits widen with it, so nothing is refused
for those dimensions. An experiment, not a product option: it has no way to tell the untouched object from one a
user's robot will never move.

Usage: .venv/bin/python experiments/kitchen-validation/freeze_unmoved.py RUN SPLIT OUT [--data data/Kitchen]
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

from dmil_deploy.data.format import load_split, read_manifest
from dmil_deploy.embodiments import FRANKA_KITCHEN
from dmil_deploy.envs.registry import task_split

FROZEN_STD = 1e6


def unmoved_dims(data: str, split: str, moved: float) -> np.ndarray:
    """The observation dimensions whose std over the split's training demonstrations is below `moved`."""
    names = task_split(read_manifest(data), split)["train"]
    obs = np.concatenate([d.observations for demos in load_split(data, "train", names).values() for d in demos])
    return np.flatnonzero(obs.astype(np.float64).std(0) < moved)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path)
    p.add_argument("split", help="the run's Kitchen split, e.g. Kitchen-Val-HingeCabinet")
    p.add_argument("out", type=Path)
    p.add_argument("--data", default="data/Kitchen")
    p.add_argument("--moved", type=float, default=1e-3, help="a dimension with a training std below this is frozen")
    args = p.parse_args()
    frozen = unmoved_dims(args.data, args.split, args.moved)
    if args.out.exists():
        raise SystemExit(f"{args.out} exists; remove it first")
    shutil.copytree(args.run, args.out, ignore=shutil.ignore_patterns("optimizer.safetensors"))
    path = args.out / "checkpoint.json"
    checkpoint = json.loads(path.read_text())
    std = np.asarray(checkpoint["normalization"]["obs_std"], np.float64)
    std[frozen] = FROZEN_STD
    checkpoint["normalization"]["obs_std"] = std.tolist()
    checkpoint["extra"]["frozen_dims"] = [FRANKA_KITCHEN.obs_names[j] for j in frozen]
    path.write_text(json.dumps(checkpoint))
    print(f"{args.out}: {len(frozen)} dimensions frozen: {', '.join(checkpoint['extra']['frozen_dims'])}")


if __name__ == "__main__":
    main()
