"""Meta-steps per second of `dmil train` with 1 rank and with 2, interleaved, at the cpu preset.

    OMP_NUM_THREADS=1 .venv/bin/torchrun --nproc-per-node 2 benchmarks/distributed_meta_step.py [--seconds 120]

Both time the whole step the trainer takes (dmil.meta_step: meta-gradients and Adam; for 2 ranks with the trainer's
shard and all-reduce, train/distributed.py) on the same random batches as benchmarks/meta_step.py (10 tasks,
Meta-world's sizes), with --threads torch threads per rank. Round by round, so drifts in machine load hit both
alike: 1 rank (rank 0 alone on all 10 tasks, rank 1 waiting at a barrier), then 2 ranks (5 tasks each). The first
round is a warm-up; it stops after --seconds. Sampling is left out (every rank draws the whole meta-batch, a few
milliseconds). Last line of output: one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from collections.abc import Callable

import torch
import torch.distributed as dist
from meta_step import ACT_DIM, OBS_DIM, random_tasks

from dmil_deploy.algo.config import TrainConfig, make_config
from dmil_deploy.algo.dmil import meta_step
from dmil_deploy.algo.networks import Hierarchy
from dmil_deploy.train.distributed import join, leave


def timed(step: Callable[[], object]) -> float:
    start = time.perf_counter()
    step()
    return time.perf_counter() - start


def go_on(is_main: bool, deadline: float, rounds: int) -> bool:
    """Rank 0 decides, so both ranks leave the loop together."""
    flag = torch.tensor([int(is_main and (rounds < 2 or time.monotonic() < deadline))])
    dist.broadcast(flag, 0)
    return bool(flag)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=120.0, help="time budget of the rounds (default: 120)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per rank (default: 1)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    world = join("cpu")
    if world.size != 2:
        raise SystemExit("run it with torchrun --nproc-per-node 2 (see --help)")
    cfg = make_config("cpu")
    tasks = random_tasks(cfg, torch.Generator().manual_seed(0), "cpu")
    models = [Hierarchy(OBS_DIM, ACT_DIM, cfg.num_skills, cfg.hidden_sizes, cfg.hidden_sizes) for _ in range(2)]
    alone, together = (torch.optim.Adam(m.parameters(), lr=cfg.outer_lr) for m in models)
    shard = world.shard(tasks)

    def one_rank() -> None:
        meta_step(models[0], alone, tasks, cfg.losses, cfg.inner)

    def two_ranks() -> None:
        meta_step(models[1], together, shard, cfg.losses, cfg.inner, len(tasks), world.all_reduce)

    times: dict[int, list[float]] = {1: [], 2: []}
    waiting_cpu = []  # rank 1's CPU time per second of waiting while rank 0 runs alone: does the barrier spin?
    deadline, rounds = time.monotonic() + args.seconds, 0
    while go_on(world.is_main, deadline, rounds):
        wall, cpu = time.perf_counter(), time.process_time()
        t1 = timed(one_rank) if world.is_main else 0.0
        dist.barrier()
        if not world.is_main:
            waiting_cpu.append((time.process_time() - cpu) / (time.perf_counter() - wall))
        t2 = timed(two_ranks)
        if rounds:  # the first round warms up
            times[1].append(t1)
            times[2].append(t2)
        rounds += 1
    spin = torch.tensor([statistics.median(waiting_cpu[1:]) if waiting_cpu[1:] else 0.0])
    dist.all_reduce(spin)
    if world.is_main:
        report(cfg, args.threads, times, float(spin))
    leave()


def report(cfg: TrainConfig, threads: int, times: dict[int, list[float]], spin: float) -> None:
    one, two = statistics.median(times[1]), statistics.median(times[2])
    print(f"torch {torch.__version__}, cpu, {threads} thread(s) per rank, {platform.processor()}")
    print(
        f"cpu preset: {cfg.depth}x{cfg.hidden}, K={cfg.num_skills}, {cfg.tasks_per_step} tasks x "
        f"{cfg.trajs_per_batch} traj x {cfg.window} steps, {cfg.inner_steps} inner step(s), second-order; "
        f"{len(times[1])} rounds (1 rank, 2 ranks, ...)"
    )
    print(f"  1 rank    {one:7.3f} s/step  ({1 / one:5.2f} steps/s)")
    print(f"  2 ranks   {two:7.3f} s/step  ({1 / two:5.2f} steps/s)")
    print(f"  ratio     {one / two:7.2f}x  (2 ranks' steps/s over 1 rank's)")
    print(f"  rank 1 used {spin:.0%} of a core while it waited for rank 0's 1-rank step")
    print(json.dumps({"one_rank_s": one, "two_ranks_s": two, "ratio": one / two, "rounds": len(times[1])}))


if __name__ == "__main__":
    main()
