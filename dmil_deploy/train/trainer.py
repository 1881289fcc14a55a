"""The training workspace: meta-trains a hierarchy on a dict of tasks, logs, checkpoints and resumes; in one process
or, launched by torchrun, on several (train/distributed.py)."""

from __future__ import annotations

import csv
import random
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dmil_deploy.algo.batch import TaskBatches
from dmil_deploy.algo.config import TrainConfig
from dmil_deploy.algo.dmil import meta_step, skill_assignment, switch_rate
from dmil_deploy.algo.networks import Hierarchy
from dmil_deploy.data.demos import Demo, Normalizer, TaskSampler
from dmil_deploy.data.future import conditioned
from dmil_deploy.data.untouched import UntouchedObjects
from dmil_deploy.embodiments import Embodiment, recorded_embodiment
from dmil_deploy.train.checkpoint import (
    Checkpoint,
    bounds_from_data,
    load_checkpoint,
    load_optimizer_state,
    make_model,
    save_checkpoint,
)
from dmil_deploy.train.distributed import World, digest, join

LOG_FIELDS = ["step", "ho_loss", "lo_loss", "switch_rate", "skill_usage", "seconds"]  # seconds: total, across resumes


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


class Trainer:
    """Meta-training of one run. `out_dir` holds the checkpoint (resumable) and `train_log.csv`.

    `world` (default: the one torchrun launched this process into, else a single process) shards each meta-batch
    over the ranks; only rank 0 writes the checkpoint, the log and progress, and every rank resumes from the same
    checkpoint."""

    def __init__(
        self,
        cfg: TrainConfig,
        tasks: dict[str, list[Demo]],
        out_dir: str | Path | None = None,
        act_bounds: tuple[list[float], list[float]] | None = None,
        control_rate_hz: float = 10.0,
        extra: dict | None = None,
        progress: bool = True,
        world: World | None = None,
    ) -> None:
        self.world = world if world is not None else join(cfg.device)
        if cfg.tasks_per_step < self.world.size:
            raise ValueError(
                f"{self.world.size} ranks but {cfg.tasks_per_step} tasks per meta-batch: every rank needs a task "
                "(give --tasks-per-step at least the number of ranks)"
            )
        self.cfg, self.out_dir = cfg, Path(out_dir) if out_dir else None
        self.progress = progress and self.world.is_main
        self.device = self.world.device(cfg.device)
        all_demos = [d for demos in tasks.values() for d in demos]
        untouched = untouched_objects(cfg, extra or {}, all_demos)
        condition = future_dims(cfg, extra or {}, all_demos[0].observations.shape[1])
        resume = self.out_dir is not None and (self.out_dir / "checkpoint.json").is_file()
        seed_everything(cfg.seed)
        if resume:
            ckpt = load_checkpoint(self.out_dir)
            check_resumable(self.out_dir, ckpt, all_demos, extra or {})
            self.norm, self.step = ckpt.normalizer, ckpt.step
            self.model = ckpt.build_model()
            self.obs_bounds = (ckpt.obs_low, ckpt.obs_high)
            self.act_bounds = (ckpt.act_low, ckpt.act_high)
            self.control_rate_hz, self.extra = ckpt.control_rate_hz, ckpt.extra
        else:
            obs_dim, act_dim = all_demos[0].observations.shape[1], all_demos[0].actions.shape[1]
            floor = least_obs_std(extra or {}, obs_dim, act_dim)
            features = obs_features(cfg, extra or {})
            # the normaliser and the observation limits span what training shows: with randomised copies, if any
            shown = all_demos + (untouched.randomized_copies(all_demos, cfg.seed) if untouched else [])
            self.norm, self.step = Normalizer.fit(shown, min_obs_std=floor, features=features), 0
            self.norm.condition = condition
            self.model = make_model(cfg, self.norm.in_dim, act_dim)
            self.obs_bounds = bounds_from_data([d.observations for d in shown])
            self.obs_bounds = untouched.widen(*self.obs_bounds) if untouched else self.obs_bounds
            self.act_bounds = act_bounds or bounds_from_data([d.actions for d in all_demos])
            self.control_rate_hz, self.extra = control_rate_hz, dict(extra or {})
            self.extra |= {"untouched_objects": untouched.describe()} if untouched else {}
        self.model.to(self.device)
        if condition is not None:  # each observation with its demonstration's own future state appended
            tasks = {name: conditioned(demos, cfg.future_horizon, condition) for name, demos in tasks.items()}
            untouched = untouched.with_condition(condition, len(self.norm.obs_mean)) if untouched else None
        generator = inner_generator(cfg, self.extra, self.obs_bounds)
        self.sampler = TaskSampler(tasks, self.norm, seed=cfg.seed, untouched=untouched, inner_generate=generator)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.outer_lr)
        if resume:
            load_optimizer_state(self.out_dir, self.optimizer)
            if "sampler_state" in self.extra:
                self.sampler.set_state(self.extra["sampler_state"])
            torch.manual_seed(cfg.seed + self.step)
        self.world.check_same("step and weights", lambda: [self.step, digest(self.model.parameters())], self.device)

    def checkpoint(self) -> Checkpoint:
        self.extra["sampler_state"] = self.sampler.get_state()
        return Checkpoint(
            config=self.cfg,
            obs_dim=len(self.norm.obs_mean),
            act_dim=self.model.act_dim,
            normalizer=self.norm,
            obs_low=self.obs_bounds[0],
            obs_high=self.obs_bounds[1],
            act_low=self.act_bounds[0],
            act_high=self.act_bounds[1],
            control_rate_hz=self.control_rate_hz,
            state_dict={k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            step=self.step,
            tasks=self.sampler.names,
            extra=self.extra,
        )

    def save(self) -> None:
        if self.out_dir is not None and self.world.is_main:
            save_checkpoint(self.checkpoint(), self.out_dir, self.optimizer)

    def train(self, steps: int | None = None) -> Hierarchy:
        """Run until `steps` (default: cfg.steps) meta-steps in total have been taken."""
        cfg, total = self.cfg, steps if steps is not None else self.cfg.steps
        self._prepare_log()
        self._seconds_before = float(self.extra.get("train_seconds", 0.0))
        bar = tqdm(total=total, initial=self.step, desc=f"meta-train {cfg.variant}", disable=not self.progress)
        start = time.perf_counter()
        while self.step < total:
            # every rank draws the whole meta-batch, so the sampler's RNG runs as in one process
            tasks = self.sampler.meta_batch(cfg.tasks_per_step, cfg.trajs_per_batch, cfg.window, cfg.inner_demos)
            stats = self._meta_step(tasks)
            self.step += 1
            bar.update(1)
            if (self.step % cfg.log_every == 0 or self.step == total) and self.world.is_main:
                row = self._log_row(stats, tasks, self._seconds_before + time.perf_counter() - start)
                bar.set_postfix(ho=f"{row['ho_loss']:.3f}", lo=f"{row['lo_loss']:.3f}", sw=f"{row['switch_rate']:.3f}")
                self._append_log(row)
            if self.step % cfg.checkpoint_every == 0:
                self.save()
            self.extra["train_seconds"] = self._seconds_before + time.perf_counter() - start
        bar.close()
        self.save()
        return self.model

    def _meta_step(self, tasks: list[TaskBatches]) -> dict[str, float]:
        """This rank's shard of the meta-batch, its gradients summed with the other ranks' before the update."""
        shard = [_to_device(tb, self.device) for tb in self.world.shard(tasks)]
        losses, inner = self.cfg.losses, self.cfg.inner
        return meta_step(
            self.model, self.optimizer, shard, losses, inner, num_tasks=len(tasks), reduce=self.world.all_reduce
        )

    def _log_row(self, stats: dict[str, float], tasks: list[TaskBatches], seconds: float) -> dict:
        """The log's row of a step: the (summed) losses, and switch rate and skill usage on the whole meta-batch."""
        high = dict(self.model.high.named_parameters())
        tau4 = [tb.tau4.to(self.device) for tb in tasks]
        usage = sum(
            skill_assignment(self.model, high, b, self.cfg.losses).mul(b.flat_mask[:, None]).sum(0) for b in tau4
        )
        usage = (usage / usage.sum().clamp_min(1.0)).tolist()
        sw = float(np.mean([switch_rate(self.model, high, b) for b in tau4]))
        return {
            "step": self.step,
            **stats,
            "switch_rate": sw,
            "skill_usage": " ".join(f"{u:.3f}" for u in usage),
            "seconds": round(seconds, 2),
        }

    def _prepare_log(self) -> None:
        """Start train_log.csv, or keep only the rows up to the resumed step (later ones are re-run)."""
        if self.out_dir is None or not self.world.is_main:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        path = self.out_dir / "train_log.csv"
        rows = [r for r in csv.DictReader(path.open()) if int(r["step"]) <= self.step] if path.exists() else []
        with path.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=LOG_FIELDS)
            writer.writeheader()
            writer.writerows(rows)

    def _append_log(self, row: dict) -> None:
        if self.out_dir is not None:
            with (self.out_dir / "train_log.csv").open("a", newline="") as f:
                csv.DictWriter(f, fieldnames=LOG_FIELDS).writerow(row)


def _to_device(tb: TaskBatches, device: torch.device) -> TaskBatches:
    return TaskBatches(tb.tau1.to(device), tb.tau2.to(device), tb.tau3.to(device), tb.tau4.to(device))


def least_obs_std(extra: dict, obs_dim: int, act_dim: int) -> np.ndarray | None:
    """The normaliser's least std per observation dimension, from the embodiment the data was recorded for (None:
    it records none). Data of other sizes than that embodiment's is refused here, before a step is taken."""
    emb = recorded_embodiment(extra)
    if emb is None:
        return None
    if (emb.obs_dim, len(emb.act_names)) != (obs_dim, act_dim):
        raise ValueError(
            f"the data has {obs_dim}-d observations and {act_dim}-d actions, but its embodiment {emb.key} "
            f"describes {emb.obs_dim}-d ({', '.join(f'{k} {d}' for k, d in emb.obs_keys)}) and "
            f"{len(emb.act_names)}-d: fix the embodiment file or the data"
        )
    return emb.min_obs_std()


def embodiment_needed(extra: dict, needs: str) -> Embodiment:
    """The embodiment the data was recorded for, which an option needs (`needs` says what for): ValueError without."""
    emb = recorded_embodiment(extra)
    if emb is None:
        raise ValueError(f"{needs}, but the data names no embodiment (--embodiment)")
    return emb


def untouched_objects(cfg: TrainConfig, extra: dict, demos: list[Demo]) -> UntouchedObjects | None:
    """The randomisation of untouched objects `cfg.randomize_untouched` asks for (None: not asked for)."""
    if not cfg.randomize_untouched:
        return None
    return UntouchedObjects.fit(embodiment_needed(extra, "--randomize-untouched needs the scene's objects"), demos)


def inner_generator(cfg: TrainConfig, extra: dict, obs_bounds) -> Callable | None:
    """What makes `cfg.inner_generate` demonstrations from one of an inner batch's, as adaptation's
    settings.generate does (targets within the training range `obs_bounds`); None: not asked for."""
    if not cfg.inner_generate:
        return None
    from dmil_deploy.deploy import generate as gen

    try:
        layout = gen.layout_of(embodiment_needed(extra, "--inner-generate needs the robot's frames"))
    except gen.GenerationUnavailable as err:
        raise ValueError(f"--inner-generate: {err}") from None
    low, high = (np.asarray(b, np.float64) for b in obs_bounds)
    return lambda obs, act, seed: gen.generate_around(obs, act, layout, low, high, cfg.inner_generate, seed)[0]


def future_dims(cfg: TrainConfig, extra: dict, obs_dim: int) -> np.ndarray | None:
    """The observation dimensions of the future state `cfg.future_horizon` conditions on (None: off)."""
    if not cfg.future_horizon:
        return None
    if not cfg.future_slots:
        return np.arange(obs_dim)
    emb = embodiment_needed(extra, "--future-slots names observation slots")
    unknown = sorted(set(cfg.future_slots) - set(emb.slices))
    if unknown:
        raise ValueError(f"--future-slots: {emb.key} has no slots {unknown} (its slots: {', '.join(emb.slices)})")
    return emb.dims_of(cfg.future_slots)


def obs_features(cfg: TrainConfig, extra: dict) -> np.ndarray | None:
    """The slot differences `cfg.obs_differences` names, as rows over the observation (None: none asked for)."""
    if not cfg.obs_differences:
        return None
    return embodiment_needed(extra, "--obs-differences names observation slots").difference_matrix(cfg.obs_differences)


def check_resumable(out_dir: Path, ckpt: Checkpoint, demos: list[Demo], extra: dict) -> None:
    """A checkpoint is resumed only on data of its own shapes and layout: anything else would fail deep inside the
    first step, or train one model on two layouts."""
    obs_dim, act_dim = demos[0].observations.shape[1], demos[0].actions.shape[1]
    theirs, ours = ckpt.extra.get("embodiment"), extra.get("embodiment")
    if (ckpt.obs_dim, ckpt.act_dim) != (obs_dim, act_dim) or (theirs and ours and theirs != ours):
        raise ValueError(
            f"{out_dir} holds a checkpoint (step {ckpt.step}) trained on {ckpt.obs_dim}-d observations and "
            f"{ckpt.act_dim}-d actions ({theirs or 'no embodiment recorded'}), but the data has {obs_dim}-d and "
            f"{act_dim}-d ({ours or 'no embodiment recorded'}): resume it only on the data it was trained on, "
            "or give another --out"
        )
