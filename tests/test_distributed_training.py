"""`dmil train` under torchrun, 2 ranks on loopback (gloo): the update of one process, exact resumes, and ranks
refused unless they start from the same checkpoint. Real processes, real collectives."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from server_harness import SUITE_THREADS
from test_meta_gradient import make_problem

from dmil_deploy import cli
from dmil_deploy.algo.config import TrainConfig
from dmil_deploy.algo.dmil import meta_step
from dmil_deploy.data.demos import Demo, Normalizer, TaskSampler
from dmil_deploy.envs import synthetic
from dmil_deploy.train.checkpoint import make_model
from dmil_deploy.train.distributed import World, join, leave
from dmil_deploy.train.trainer import Trainer, seed_everything

REPO = Path(__file__).resolve().parents[1]
# 3 tasks per meta-batch: shards of 2 and 1 tasks, so a per-rank mean instead of the global one would show
TINY = ["--hidden", "16", "--depth", "1", "--demos-per-task", "3", "--tasks-per-step", "3", "--log-every", "1"]
LOOPBACK = {"OMP_NUM_THREADS": str(SUITE_THREADS), "GLOO_SOCKET_IFNAME": "lo", "MASTER_ADDR": "127.0.0.1"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun(*args: str) -> str:
    """torchrun with 2 ranks on loopback, this checkout first on the path; returns the ranks' stdout."""
    launch = ["-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr", "127.0.0.1"]
    env = {**os.environ, **LOOPBACK, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, *launch, "--master-port", str(free_port()), *args]
    res = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    return res.stdout


def torchrun_train(out: Path, steps: int) -> str:
    """`dmil train` on the synthetic suite, 2 ranks."""
    return torchrun("-m", "dmil_deploy.cli", "train", "--out", str(out), "--steps", str(steps), *TINY)


def train_in_one_process(out: Path, steps: int) -> None:
    assert cli.main(["train", "--out", str(out), "--steps", str(steps), *TINY]) == 0


def saved_tensors(run: Path) -> dict[str, torch.Tensor]:
    """Weights and Adam's moments (after one step, exp_avg is 0.1 x the gradient)."""
    weights, moments = load_file(str(run / "weights.safetensors")), load_file(str(run / "optimizer.safetensors"))
    return {f"weights.{k}": v for k, v in weights.items()} | {f"adam.{k}": v for k, v in moments.items()}


def log_rows(run: Path) -> list[list[float]]:
    """train_log.csv's numbers but the wall time."""
    lines = (run / "train_log.csv").read_text().splitlines()[1:]
    return [[float(x) for x in line.rsplit(",", 1)[0].replace(" ", ",").split(",")] for line in lines]


def assert_tensors_close(ours: dict[str, torch.Tensor], theirs: dict[str, torch.Tensor], **tolerance) -> None:
    assert set(ours) == set(theirs)
    for name in ours:
        torch.testing.assert_close(ours[name], theirs[name], msg=name, **tolerance)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """2 ranks: 1 step (kept as `step1`), resumed to 4 (`stopped`); 4 steps in one go (`straight`)."""
    root = tmp_path_factory.mktemp("torchrun")
    first = torchrun_train(root / "stopped", steps=1)
    shutil.copytree(root / "stopped", root / "step1")
    resumed = torchrun_train(root / "stopped", steps=4)
    torchrun_train(root / "straight", steps=4)
    assert first.count("wrote") == 1 and resumed.count("resuming") == 1  # rank 0 alone speaks
    return {"step1": root / "step1", "stopped": root / "stopped", "straight": root / "straight"}


@pytest.mark.outcome
def test_two_ranks_take_the_step_of_one_process(runs, tmp_path) -> None:
    """Float32 (the trainer's precision): the gradients and weights agree to its rounding, far below one step's
    size (outer_lr 3e-3); the float64 test below shows the rest is rounding too."""
    train_in_one_process(tmp_path / "one", steps=1)
    assert_tensors_close(saved_tensors(runs["step1"]), saved_tensors(tmp_path / "one"), rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(log_rows(runs["step1"]), log_rows(tmp_path / "one"), rtol=1e-5, atol=1e-7)


def test_resume_under_torchrun_continues_exactly(runs) -> None:
    assert_tensors_close(saved_tensors(runs["stopped"]), saved_tensors(runs["straight"]), rtol=0, atol=0)
    assert log_rows(runs["stopped"]) == log_rows(runs["straight"])
    sampler = [json.loads((runs[r] / "checkpoint.json").read_text())["extra"]["sampler_state"] for r in runs]
    assert sampler[1] == sampler[2] != sampler[0]


@pytest.mark.outcome
def test_resume_with_another_number_of_ranks(runs, tmp_path) -> None:
    """A 2-rank checkpoint resumed by one process follows the 2-rank run to float tolerance."""
    shutil.copytree(runs["step1"], tmp_path / "one")
    train_in_one_process(tmp_path / "one", steps=4)
    assert_tensors_close(saved_tensors(tmp_path / "one"), saved_tensors(runs["straight"]), rtol=1e-5, atol=1e-6)


def tiny_tasks() -> dict[str, list[Demo]]:
    return synthetic.make_dataset(synthetic.train_tasks()[:2], 2, seed=0)


def tiny_trainer(out: Path | None, world: World | None = None, tasks_per_step: int = 2, steps: int = 1) -> Trainer:
    config = synthetic.synthetic_config(hidden=8, depth=1, tasks_per_step=tasks_per_step, inner_steps=1, steps=steps)
    return Trainer(config, tiny_tasks(), out_dir=out, progress=False, world=world)


def test_one_process_takes_the_plain_steps() -> None:
    """Without torchrun, the trainer's steps are bit for bit the plain loop over whole meta-batches."""
    trainer = tiny_trainer(None, steps=3)
    cfg, tasks = trainer.cfg, tiny_tasks()
    seed_everything(cfg.seed)
    demos = [d for task in tasks.values() for d in task]
    model = make_model(cfg, demos[0].observations.shape[1], demos[0].actions.shape[1])
    sampler = TaskSampler(tasks, Normalizer.fit(demos), cfg.seed)
    optimizer = torch.optim.Adam(model.parameters(), cfg.outer_lr)
    for _ in range(3):
        batch = sampler.meta_batch(cfg.tasks_per_step, cfg.trajs_per_batch, cfg.window)
        meta_step(model, optimizer, batch, cfg.losses, cfg.inner)
    trained = trainer.train().state_dict()
    assert all(torch.equal(trained[name], weights) for name, weights in model.state_dict().items())


def test_every_rank_needs_a_task(tmp_path) -> None:
    with pytest.raises(ValueError, match="2 ranks but 1 tasks per meta-batch"):
        tiny_trainer(tmp_path, World(rank=0, size=2), tasks_per_step=1)


F64 = TrainConfig(num_skills=3, inner_steps=2, inner_lr=0.3, continuity=0.5, outer_lr=0.01)


def sharded_worker(out: Path) -> None:
    """One rank (this file run by torchrun): a float64 meta-step on its shard of 3 tasks, then a Trainer whose
    checkpoint is not rank 0's."""
    world = join("cpu")
    model, tasks = make_problem(seed=3)
    optimizer = torch.optim.Adam(model.parameters(), lr=F64.outer_lr)
    stats = meta_step(model, optimizer, world.shard(tasks), F64.losses, F64.inner, len(tasks), world.all_reduce)
    if world.is_main:
        grads = {f"grad.{n}": p.grad.contiguous() for n, p in model.named_parameters()}
        save_file(grads | {f"weights.{n}": p.detach() for n, p in model.named_parameters()}, str(out / "two.st"))
        (out / "stats.json").write_text(json.dumps(stats))
    try:  # rank 0 resumes the checkpoint in its directory, rank 1 finds none in its own
        tiny_trainer(out / f"rank{world.rank}", world)
    except ValueError as err:
        (out / f"refused{world.rank}.txt").write_text(str(err))
    leave()


def test_sharded_step_equals_one_process_in_float64_and_ranks_must_agree(tmp_path) -> None:
    """The convention itself, in float64 on uneven shards (2 + 1 tasks): each rank's share of the mean, summed
    by the all-reduce, is the one-process gradient to 1e-12; and ranks that resumed different checkpoints stop."""
    tiny_trainer(tmp_path / "rank0").train()
    torchrun(__file__, str(tmp_path))

    model, tasks = make_problem(seed=3)
    stats = meta_step(model, torch.optim.Adam(model.parameters(), lr=F64.outer_lr), tasks, F64.losses, F64.inner)
    one = {f"grad.{n}": p.grad for n, p in model.named_parameters()}
    one |= {f"weights.{n}": p.detach() for n, p in model.named_parameters()}
    assert_tensors_close(load_file(str(tmp_path / "two.st")), one, rtol=1e-12, atol=1e-14)
    assert json.loads((tmp_path / "stats.json").read_text()) == pytest.approx(stats, rel=1e-12)
    for rank in (0, 1):
        refusal = (tmp_path / f"refused{rank}.txt").read_text()
        assert "do not start from the same step and weights" in refusal and "rank 1: [0.0" in refusal


if __name__ == "__main__":
    sharded_worker(Path(sys.argv[1]))
