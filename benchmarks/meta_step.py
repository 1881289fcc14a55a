"""Meta-steps per second: this implementation against a reference computed the way the authors' code does it.

The reference (dmil_deploy/algo/reference.py): separate MLPs for the high level and for each skill, manual functional
parameters, a Python loop over tasks, labels and assignments under no_grad, every skill evaluated on every state
and masked in LI and LO, second-order through autograd.grad(create_graph=True). Both compute the same
meta-gradient (tests/test_meta_gradient.py checks it in float64); here both run on the same random batches, in
float32, alternating, in one process. Ours is timed for the gradient only (the optimizer step is excluded from
both). Last line of output: one JSON object with the figures.

    python benchmarks/meta_step.py                # cpu preset (10 tasks) and the paper's size
    python benchmarks/meta_step.py --skip-paper   # cpu preset only
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch

from dmil_deploy.algo import reference
from dmil_deploy.algo.batch import Batch, TaskBatches
from dmil_deploy.algo.config import TrainConfig, make_config
from dmil_deploy.algo.dmil import meta_gradients
from dmil_deploy.algo.networks import Hierarchy

OBS_DIM, ACT_DIM = 39, 4  # Meta-world's Sawyer


def random_tasks(cfg: TrainConfig, gen: torch.Generator, device: str) -> list[TaskBatches]:
    def batch() -> Batch:
        shape = (cfg.trajs_per_batch, cfg.window)
        return Batch(
            torch.randn(*shape, OBS_DIM, generator=gen).to(device),
            torch.randn(*shape, ACT_DIM, generator=gen).to(device),
            torch.ones(*shape).to(device),
        )

    return [TaskBatches(batch(), batch(), batch(), batch()) for _ in range(cfg.tasks_per_step)]


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_ours(model: Hierarchy, tasks, cfg, device) -> float:
    model.zero_grad(set_to_none=True)
    sync(device)
    start = time.perf_counter()
    meta_gradients(model, tasks, cfg.losses, cfg.inner)
    sync(device)
    return time.perf_counter() - start


def time_reference(model: Hierarchy, tasks, cfg, device) -> float:
    high, skills = reference.from_model(model)
    sync(device)
    start = time.perf_counter()
    reference.meta_gradient(high, skills, tasks, cfg)
    sync(device)
    return time.perf_counter() - start


def measure(name: str, cfg: TrainConfig, repeats: int, device: str) -> dict:
    torch.manual_seed(0)
    model = Hierarchy(OBS_DIM, ACT_DIM, cfg.num_skills, cfg.hidden_sizes, cfg.hidden_sizes).to(device)
    tasks = random_tasks(cfg, torch.Generator().manual_seed(0), device)
    time_ours(model, tasks, cfg, device)  # warm-up both
    time_reference(model, tasks, cfg, device)
    ours, ref = [], []
    for _ in range(repeats):  # alternate, so drifts in machine load hit both alike
        ours.append(time_ours(model, tasks, cfg, device))
        ref.append(time_reference(model, tasks, cfg, device))
    o, r = statistics.median(ours), statistics.median(ref)
    desc = (
        f"{name}: {cfg.depth}x{cfg.hidden}, K={cfg.num_skills}, {cfg.tasks_per_step} tasks x {cfg.trajs_per_batch} "
        f"traj x {cfg.window} steps, {cfg.inner_steps} inner step(s), "
        f"{'first' if cfg.first_order else 'second'}-order, {repeats} repeats"
    )
    print(desc)
    print(f"  ours       {o:8.3f} s/step  ({1 / o:6.2f} steps/s)")
    print(f"  reference  {r:8.3f} s/step  ({1 / r:6.2f} steps/s)")
    print(f"  speedup    {r / o:8.2f}x")
    return {"ours_s": o, "reference_s": r, "speedup": r / o}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats at the cpu preset (default: 5)")
    parser.add_argument("--paper-repeats", type=int, default=2, help="timed repeats at the paper's size (default: 2)")
    parser.add_argument("--skip-paper", action="store_true", help="skip the paper's size (minutes on a CPU)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, device {args.device}, {torch.get_num_threads()} threads, {platform.processor()}")
    out: dict = {"device": args.device, "threads": torch.get_num_threads()}
    cpu = measure("cpu preset", make_config("cpu", tasks_per_step=10), args.repeats, args.device)
    out.update({"speedup": cpu["speedup"], "cpu_ours_s": cpu["ours_s"], "cpu_reference_s": cpu["reference_s"]})
    if not args.skip_paper:
        paper = measure("paper's size", make_config("paper", tasks_per_step=10), args.paper_repeats, args.device)
        out.update(
            {
                "speedup_paper": paper["speedup"],
                "paper_ours_s": paper["ours_s"],
                "paper_reference_s": paper["reference_s"],
            }
        )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
