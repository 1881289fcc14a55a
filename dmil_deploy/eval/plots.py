"""Pictures for the results pages (docs/results/): training curves, and sub-skill probabilities along time
before/after adaptation."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_training_curves(runs: list[str | Path], out: str | Path) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    for run in runs:
        rows = list(csv.DictReader(open(Path(run) / "train_log.csv")))  # noqa: SIM115
        step = [int(r["step"]) for r in rows]
        for ax, key in zip(axes, ("ho_loss", "lo_loss", "switch_rate"), strict=True):
            ax.plot(step, [float(r[key]) for r in rows], label=Path(run).name)
    for ax, title in zip(axes, ("HO loss (high level)", "LO loss (sub-skills)", "switch rate"), strict=True):
        ax.set_title(title)
        ax.set_xlabel("meta-step")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return Path(out)


def plot_skill_probabilities(checkpoint: str | Path, data: str | Path, tasks: list[str], out: str | Path) -> Path:
    """p(z | s_t) along a held-out few-shot demonstration of each task, before and after 1-shot adaptation."""
    import torch

    from dmil_deploy.data.format import read_fewshot, read_manifest
    from dmil_deploy.deploy.adaptation import adapt
    from dmil_deploy.envs.registry import SIMULATORS
    from dmil_deploy.train.export import bundle_from_checkpoint

    bundle = bundle_from_checkpoint(checkpoint)
    sim = SIMULATORS.get(read_manifest(data).get("env", ""))
    plt = _pyplot()
    fig, axes = plt.subplots(len(tasks), 2, figsize=(11, 2.1 * len(tasks)), squeeze=False)
    for row, task in enumerate(tasks):
        demos = read_fewshot(data, task, 2)  # one to adapt on, one to draw
        support, query = demos[0], demos[1]
        policy = adapt(bundle, [support])
        obs = torch.from_numpy(bundle.normalizer.norm_obs(query.observations))
        for col, (title, params) in enumerate((("before adaptation", bundle.params), ("after 1-shot", policy.params))):
            with torch.no_grad():
                from dmil_deploy.algo.networks import high_logits

                probs = torch.softmax(high_logits(bundle.model, params.high, obs), -1).numpy()
            ax = axes[row][col]
            ax.stackplot(np.arange(len(probs)), probs.T, labels=[f"skill {k}" for k in range(probs.shape[1])])
            ax.set_ylim(0, 1)
            ax.set_title(f"{task}: {title}", fontsize=9)
            for step, stage in sim.stages(task, query.observations) if sim else []:  # where each stage completed
                ax.axvline(step, color="k", lw=0.8, ls="--")
                ax.text(step, 0.03, stage, fontsize=7, ha="right", va="bottom", rotation=90)
    axes[0][0].legend(fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("time step")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return Path(out)
