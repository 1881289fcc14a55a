"""Pictures for the results pages (docs/results/): training curves, sub-skill probabilities along time
before/after adaptation, and one episode (a recorded one, `dmil plot --episode`, or a dmil-sim run): the sub-skill
strip, the observation and action traces, stage marks, the outcome."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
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


OBS_TRACES = 12  # observation values drawn (the first ones; a legend beyond that is unreadable)


@dataclass
class EpisodeTrace:
    """What an episode's figure shows; `times` are seconds, or steps where `x_label` says so."""

    task: str
    facts: str  # robot, model, version, ...: the title's second line
    outcome: str
    times: np.ndarray
    skills: np.ndarray
    observations: np.ndarray  # (T, obs_dim)
    actions: np.ndarray  # (T, act_dim)
    obs_names: list[str] | None = None
    act_names: list[str] | None = None
    stages: list[tuple[int, str]] = field(default_factory=list)  # (frame, name) of each stage completed
    errors: list[tuple[float, str]] = field(default_factory=list)  # (time, code) of each refused query
    x_label: str = "time (s)"


def _names(names: list[str] | None, count: int, prefix: str) -> list[str]:
    return list(names) if names and len(names) == count else [f"{prefix}[{i}]" for i in range(count)]


def draw_episode(trace: EpisodeTrace, out: str | Path) -> Path:
    """The sub-skill strip (a colour per skill, grey: a hold), the observation and action traces under it on one
    time axis, dashed lines where a stage completed, red ticks where a query was refused; the title names the
    task, the robot and version, and the outcome."""
    from matplotlib.patches import Patch

    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(11, 6.6), sharex=True, gridspec_kw={"height_ratios": [0.7, 2, 2]})
    t = np.asarray(trace.times, float)
    end = t[-1] + (t[-1] - t[-2] if len(t) > 1 else 1.0) if len(t) else 1.0
    cmap = plt.get_cmap("tab10")
    skills = sorted({int(k) for k in trace.skills})
    for k in skills:  # one span per run of a skill
        where = np.asarray(trace.skills) == k
        edges = np.flatnonzero(np.diff(np.concatenate([[0], where.astype(int), [0]])))
        for begin, stop in zip(edges[::2], edges[1::2], strict=True):
            right = t[stop] if stop < len(t) else end
            axes[0].axvspan(t[begin], right, color="0.75" if k < 0 else cmap(k % 10), lw=0)
    for when, _ in trace.errors:
        axes[0].axvline(when, color="red", lw=1.2)
    axes[0].set_yticks([])
    axes[0].set_ylabel("sub-skill", rotation=0, ha="right", va="center")
    legend = [Patch(color="0.75" if k < 0 else cmap(k % 10), label="hold" if k < 0 else f"skill {k}") for k in skills]
    if trace.errors:
        legend.append(Patch(color="red", label=f"refused ({len(trace.errors)})"))
    axes[0].legend(handles=legend, fontsize=7, ncol=len(legend), loc="lower left", bbox_to_anchor=(0, 1.0))
    shown = min(OBS_TRACES, trace.observations.shape[1])
    for i, name in enumerate(_names(trace.obs_names, trace.observations.shape[1], "obs")[:shown]):
        axes[1].plot(t, trace.observations[:, i], lw=0.9, label=name)
    more = trace.observations.shape[1] - shown
    axes[1].set_ylabel("observation" + (f"\n(first {shown}; {more} more)" if more > 0 else ""))
    for i, name in enumerate(_names(trace.act_names, trace.actions.shape[1], "action")):
        axes[2].plot(t, trace.actions[:, i], lw=0.9, label=name)
    axes[2].set_ylabel("action (as served)")
    for ax in axes[1:]:
        ax.legend(fontsize=6, loc="center left", bbox_to_anchor=(1.0, 0.5), ncol=1 + shown // 13)
    for frame, stage in trace.stages:
        for ax in axes:
            ax.axvline(t[min(frame, len(t) - 1)], color="k", lw=0.8, ls="--")
        axes[2].text(t[min(frame, len(t) - 1)], 0.02, stage, transform=axes[2].get_xaxis_transform(), fontsize=7,
                     rotation=90, ha="right", va="bottom")  # fmt: skip
    axes[2].set_xlabel(trace.x_label)
    fig.suptitle(f"{trace.task}: {trace.outcome}\n{trace.facts}", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return Path(out)


def plot_episode(path: str | Path, out: str | Path, task: str | None = None) -> Path:
    """A recorded episode (an MCAP file of dmil-server's recorder). With `task`, the stages the robot's simulator
    can tell from the observations (dmil_deploy/envs/registry.py `Simulator.stages`) are marked."""
    from dmil_deploy.data.recorded import read_episode
    from dmil_deploy.envs.registry import SIMULATORS

    ep = read_episode(path)
    meta = ep.meta
    embodiment = str(meta.get("embodiment") or "").split("/")[0]
    sim = next((s for s in SIMULATORS.values() if s.embodiment == embodiment), None)
    stages = sim.stages(task, ep.observations) if sim is not None and task and len(ep) else []
    outcome = f"{len(ep)} acts, {len(ep.errors)} refused, closed by {meta.get('closed_by')}"
    if stages:
        outcome += f"; {len(stages)} stage(s) completed"
    facts = (f"robot {meta.get('robot_id')} · model {meta.get('model')} v{meta.get('version')} "
             f"(bundle {str(meta.get('bundle'))[:12]}) · {meta.get('embodiment')} · episode {meta.get('episode')}"
             + (f" (mark {meta.get('mark')})" if meta.get("mark") is not None else ""))  # fmt: skip
    trace = EpisodeTrace(task or str(meta.get("task")), facts, outcome, ep.times, ep.skills, ep.observations,
                         ep.actions, meta.get("obs_names"), meta.get("act_names"), stages, ep.errors)  # fmt: skip
    return draw_episode(trace, out)
