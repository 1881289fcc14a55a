"""`dmil evaluate`: the paper's few-shot protocol on Meta-world.

For each task of a split and each k in `shots`: draw k demonstrations from the task's few-shot file (seeds from the
few-shot range), adapt (`deploy.adaptation.adapt`, the same function the server calls), then roll out `episodes`
evaluation episodes on fresh variations (seeds from the evaluation range), up to `max_steps` steps; an episode
succeeds if `info["success"]` is ever true. Success within 300 steps (the authors' limit) is recorded as well.
Each (task, k) runs in its own worker process.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dmil_deploy.deploy.playback import PLAYBACK, playback_policy
from dmil_deploy.embodiments import EMBODIMENTS
from dmil_deploy.envs.registry import simulator
from dmil_deploy.envs.rollout import Episode, eval_seed, run_episode
from dmil_deploy.settings import AdaptSettings, adapt_option

AUTHORS_LIMIT = 300
SPLIT_OF_HELP = (
    "take the train / test split of this suite of the data's simulator (its tasks must have been collected) "
    "instead of the collected one, e.g. Kitchen-TopBurner on data collected as Kitchen"
)
TASKS_HELP = "only these tasks of the chosen splits, separated by spaces (a validation set; default: every task)"


@dataclass
class EvalConfig:
    """Few-shot evaluation of a checkpoint on a collected suite."""

    shots: list[int] = field(
        default_factory=lambda: [1, 3], metadata={"help": "k values (demonstrations per adaptation)"}
    )
    episodes: int = field(default=20, metadata={"help": "evaluation episodes per task and k"})
    max_steps: int = field(default=500, metadata={"help": "episode limit (success within 300 is also recorded)"})
    draw: int = field(default=0, metadata={"help": "which draw of few-shot demonstrations (seeds the choice)"})
    workers: int = field(default=os.cpu_count() or 1, metadata={"help": "parallel worker processes"})
    splits: list[str] = field(
        default_factory=lambda: ["train", "test"], metadata={"help": "which of the suite's task splits to evaluate"}
    )
    split_of: str | None = field(default=None, metadata={"help": SPLIT_OF_HELP})
    tasks: list[str] = field(default_factory=list, metadata={"help": TASKS_HELP, "commas": False})
    eval_block: int = field(
        default=0,
        metadata={"help": "which block of evaluation seeds (0: the final tables'; a validation study takes another)"},
    )
    adapt: AdaptSettings = adapt_option("test-time adaptation (left out: the run's own; the seed: the draw)")
    playback: str | None = field(
        default=None,
        metadata={
            "help": "instead of adapting, play the demonstrations back with no learning: replay (the first one's "
            "actions, open loop) or lookup (the action of the nearest demonstration state, searched 20 steps ahead "
            "of the last used); the checkpoint's weights are not used. The bar an adapted policy must clear",
            "choices": list(PLAYBACK),
        },
    )

    def __post_init__(self) -> None:
        self.adapt = AdaptSettings.of(self.adapt).check()
        if self.eval_block < 0:
            raise ValueError(f"eval_block must be 0 or more, not {self.eval_block}")


def episode_row(episode: Episode, scene: SceneDistance | None = None) -> dict:
    """An evaluation episode as its result row: success within the limit and within the authors' 300 steps, and
    how far its scene lies from the demonstrations adapted on (`scene`; a simulator with a fixed scene has none)."""
    first = episode.first_success
    return {
        "seed": episode.seed,
        "success": first >= 0,
        "success_300": 0 <= first < AUTHORS_LIMIT,
        "first_success": first,
        "steps": episode.steps,
        **({"score": episode.score} if episode.score else {}),
        **({"demo_distance": scene.of(episode.observations[0])} if scene and episode.observations else {}),
    }


@dataclass(frozen=True)
class SceneDistance:
    """How far an episode's scene (its first observation's scene slots: the object's and the goal's positions) lies
    from the nearest demonstration's first one, in the slots' units (metres): what tells an episode near its
    demonstration from one far from it."""

    dims: np.ndarray  # the observation dimensions of the scene slots
    demo_scenes: np.ndarray  # [demos, len(dims)]

    @classmethod
    def of_demos(cls, env: str, demos: list) -> SceneDistance | None:
        sim = simulator(env)
        if not sim.scene:
            return None
        dims = EMBODIMENTS[sim.embodiment].dims_of(sim.scene)
        return cls(dims, np.stack([np.asarray(d.observations[0], np.float64)[dims] for d in demos]))

    def of(self, obs: np.ndarray) -> float:
        scene = np.asarray(obs, np.float64)[self.dims]
        return float(np.linalg.norm(self.demo_scenes - scene, axis=1).min())


BEST_OF = 5  # the authors' Kitchen evaluation keeps the best 5 of 20 rollouts; reported beside, never as the headline


def mean_scores(episodes: list[dict]) -> dict[str, float]:
    """Each score's mean over the episodes, and its mean over the best BEST_OF of them (`best5_<name>`)."""
    out = {}
    for name in episodes[0]["score"]:
        values = sorted((float(e["score"][name]) for e in episodes), reverse=True)
        out[name] = float(np.mean(values))
        out[f"best{BEST_OF}_{name}"] = float(np.mean(values[:BEST_OF]))
    return out


def choose_demos(demos: list, k: int, draw: int, task: str) -> list:
    rng = np.random.default_rng([draw, k, *task.encode()])
    return [demos[i] for i in sorted(rng.choice(len(demos), size=k, replace=False))]


def lookup_dims(env: str) -> np.ndarray | None:
    """The observation dimensions a playback lookup compares: the simulator's lookup slots (None: all)."""
    sim = simulator(env)
    return EMBODIMENTS[sim.embodiment].dims_of(sim.lookup) if sim.lookup else None


def eval_job(args: tuple) -> dict:
    checkpoint, data, env, task, k, cfg = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    from dmil_deploy.data.format import read_fewshot
    from dmil_deploy.deploy.adaptation import adapt
    from dmil_deploy.train.export import load_policy_source

    bundle = load_policy_source(checkpoint)
    demos = choose_demos(read_fewshot(data, task, k), k, cfg.draw, task)
    if cfg.playback:
        policy, adaptation = playback_policy(cfg.playback, demos, lookup_dims(env)), {"playback": cfg.playback}
    else:
        settings = replace(cfg.adapt, seed=cfg.draw if cfg.adapt.seed is None else cfg.adapt.seed)
        policy = adapt(bundle, demos, settings, backend="numpy")
        adaptation = policy.report.to_dict()
    adapter = simulator(env).make_adapter(task)
    scene = SceneDistance.of_demos(env, demos)
    start = time.perf_counter()
    episodes = [
        episode_row(run_episode(adapter, policy, eval_seed(i, cfg.eval_block), cfg.max_steps), scene)
        for i in range(cfg.episodes)
    ]
    adapter.close()
    return {
        "task": task,
        "k": k,
        "success": float(np.mean([e["success"] for e in episodes])),
        "success_300": float(np.mean([e["success_300"] for e in episodes])),
        **({"score": mean_scores(episodes)} if episodes and "score" in episodes[0] else {}),
        "demo_seeds": [d.info.get("seed") for d in demos],
        "adaptation": adaptation,
        "episodes": episodes,
        "rollout_seconds": time.perf_counter() - start,
    }


def few_shot_plan(
    data: str | Path,
    splits: list[str] | str,
    shots: list[int] | str,
    split_of: str | None = None,
    only: list[str] | None = None,
) -> tuple[dict, list[str], list[tuple[str, str]], list[int]]:
    """The collected suite's manifest, the chosen splits, their (split, task) pairs and the k values (lists, or the
    comma-separated strings of configs recorded before). split_of: another suite's split of the same data. only:
    these tasks of the chosen splits (a validation set); a name that is in none of them is refused."""
    from dmil_deploy.data.format import read_manifest
    from dmil_deploy.envs.registry import task_split

    manifest = read_manifest(data)
    if not manifest:
        raise FileNotFoundError(
            f"{data}/manifest.json is missing: evaluation reads the task split from it (`dmil collect` and `dmil "
            "import` write one; a minimal one by hand: docs/data-format.md)"
        )
    names = [s.strip() for s in (splits.split(",") if isinstance(splits, str) else splits) if s.strip()]
    split = task_split(manifest, split_of)
    tasks = [(name, t) for name in names for t in split.get(name, [])]
    if not tasks:
        raise ValueError(
            f"the splits {names} of {data} hold no tasks (its manifest's split: "
            f"{ {k: len(v) for k, v in split.items()} }): choose others with --splits, or list tasks in the manifest"
        )
    if only:
        unknown = sorted(set(only) - {t for _, t in tasks})
        if unknown:
            raise ValueError(f"--tasks {unknown}: not in the splits {names} of {data}")
        tasks = [(name, t) for name, t in tasks if t in set(only)]
    return manifest, names, tasks, [int(k) for k in (shots.split(",") if isinstance(shots, str) else shots)]


def evaluate(checkpoint: str | Path, data: str | Path, cfg: EvalConfig, progress: bool = True) -> dict:
    manifest, splits, tasks, shots = few_shot_plan(data, cfg.splits, cfg.shots, cfg.split_of, cfg.tasks)
    from dmil_deploy.envs.registry import SIMULATORS

    trained = training_record(checkpoint)
    env = manifest.get("env")
    if env not in SIMULATORS:
        raise ValueError(
            f"dmil evaluate rolls adapted policies out in a simulator, and the data at {data} names none (env "
            f"{env!r}; simulators: {', '.join(SIMULATORS)}): on a robot's own data, measure the held-out imitation "
            "error with `dmil heldout`, and closed-loop success on the robot through dmil-server"
        )
    jobs = [(str(checkpoint), str(data), env, t, k, cfg) for _, t in tasks for k in shots]
    start = time.perf_counter()
    results = []
    bar = tqdm(total=len(jobs), desc=f"evaluate {Path(checkpoint).name}", unit="task", disable=not progress)
    if cfg.workers > 1 and len(jobs) > 1:
        with mp.get_context("spawn").Pool(min(cfg.workers, len(jobs))) as pool:
            for r in pool.imap_unordered(eval_job, jobs):
                results.append(r)
                bar.update(1)
    else:
        for job in jobs:
            results.append(eval_job(job))
            bar.update(1)
    bar.close()
    split_of = {t: s for s, t in tasks}
    summary: dict = {}
    for split in splits:
        for k in shots:
            rows = [r for r in results if split_of[r["task"]] == split and r["k"] == k]
            if rows:
                summary[f"{split}/{k}-shot"] = {
                    "success": float(np.mean([r["success"] for r in rows])),
                    "success_300": float(np.mean([r["success_300"] for r in rows])),
                    "tasks": len(rows),
                }
    return {
        "checkpoint": str(checkpoint),
        **trained,
        "data": str(data),
        "suite": cfg.split_of or manifest.get("suite"),
        "eval_config": asdict(cfg),
        "summary": summary,
        "splits": {split: [t for s, t in tasks if s == split] for split in splits},
        "per_task": sorted(results, key=lambda r: (r["task"], r["k"])),
        "eval_seconds": time.perf_counter() - start,
    }


def training_record(path: str | Path) -> dict:
    """What a result records of the training behind what it evaluated: a checkpoint's config, step and wall time, or
    a bundle's (its spec's training config and provenance; a bundle has no wall time) with its adaptation defaults."""
    if (Path(path) / "spec.json").is_file():
        spec = json.loads((Path(path) / "spec.json").read_text())
        return {
            "variant": spec["training_config"].get("variant", "dmil"),
            "train_config": spec["training_config"],
            "train_step": spec.get("provenance", {}).get("checkpoint_step"),
            "train_seconds": None,
            "bundle_adaptation": spec.get("adaptation"),
        }
    from dmil_deploy.train.checkpoint import load_checkpoint

    ckpt = load_checkpoint(path)
    return {
        "variant": ckpt.config.variant,
        "train_config": ckpt.config.to_dict(),
        "train_step": ckpt.step,
        "train_seconds": ckpt.extra.get("train_seconds") or _logged_seconds(path),
    }


def _logged_seconds(checkpoint: str | Path) -> float | None:
    """Wall time from the run's train_log.csv (runs that predate `train_seconds` in the checkpoint)."""
    import csv

    log = Path(checkpoint) / "train_log.csv"
    rows = list(csv.DictReader(log.open())) if log.is_file() else []
    return float(rows[-1]["seconds"]) if rows else None


def write_results(result: dict, out: str | Path) -> Path:
    from dmil_deploy.deploy.bundle import code_version

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {**result, "code_version": code_version()}
    out.write_text(json.dumps(result, indent=1))
    return out
