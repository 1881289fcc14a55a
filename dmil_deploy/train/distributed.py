"""Meta-training over several processes, launched by torchrun: the same `dmil train`, configs and checkpoints.

DDP's gradient hooks do not support the double backward of second-order MAML, so the gradients are all-reduced
explicitly, once per step, before the optimiser (as learn2learn's distributed MAML does). Every rank draws the
whole meta-batch with the sampler's one RNG, exactly as one process would, and computes the meta-gradients of its
shard (tasks rank, rank + size, ...), each task's loss divided by the size of the WHOLE meta-batch. The all-reduce
(SUM) then gives every rank the mean gradient one process computes, and every rank takes the same optimiser step.
"""

from __future__ import annotations

import hashlib
import os
import sys
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import torch
import torch.distributed as dist

T = TypeVar("T")


@dataclass(frozen=True)
class World:
    """This process's place in a run: rank `rank` of `size`, `local_rank` on its node. World() is one process."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        """Rank 0, the only one that writes checkpoints, the log and progress."""
        return self.rank == 0

    def shard(self, tasks: Sequence[T]) -> list[T]:
        """This rank's tasks of a meta-batch: every size-th from its rank (shards differ in length by one at most)."""
        return list(tasks[self.rank :: self.size])

    def device(self, name: str) -> torch.device:
        """Each rank of a node takes its own GPU, cuda:LOCAL_RANK."""
        device = torch.device(name)
        return torch.device("cuda", self.local_rank) if device.type == "cuda" and self.size > 1 else device

    def all_reduce(self, model: torch.nn.Module, stats: dict[str, float]) -> dict[str, float]:
        """Sum the ranks' gradients (in place, one flat buffer: one collective) and their loss statistics."""
        if self.size == 1:
            return stats
        params = list(model.parameters())
        # every rank sends the same layout: a parameter none of this rank's tasks reached contributes zeros
        grads = [torch.zeros_like(p) if p.grad is None else p.grad for p in params]
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        for p, summed in zip(params, flat.split([g.numel() for g in grads]), strict=True):
            p.grad = summed.view_as(p)
        values = torch.tensor(list(stats.values()), dtype=torch.float64, device=flat.device)
        dist.all_reduce(values)
        return dict(zip(stats, values.tolist(), strict=True))

    def check_same(self, what: str, values: Callable[[], list[float]], device: torch.device) -> None:
        """Raise unless every rank holds the same `values()`: ranks that resumed from different checkpoints (an --out
        that the nodes do not share) would otherwise train on in disagreement, or hang. One process computes
        nothing (the values may be a digest of every weight)."""
        if self.size == 1:
            return
        mine = torch.tensor(values(), dtype=torch.float64, device=device)
        every = [torch.empty_like(mine) for _ in range(self.size)]
        dist.all_gather(every, mine)
        if any(not torch.equal(theirs, every[0]) for theirs in every):
            ranks = ", ".join(f"rank {r}: {t.tolist()}" for r, t in enumerate(every))
            raise ValueError(
                f"the ranks do not start from the same {what} ({ranks}): every rank must read the same checkpoint, "
                "so give an --out that all nodes share"
            )


def digest(tensors: Iterable[torch.Tensor]) -> int:
    """48 bits of a SHA-256 of the tensors' bytes: exact in a float64 and the same on any machine (a sum of the
    values would depend on the hardware's order of summation)."""
    sha = hashlib.sha256()
    for t in tensors:
        sha.update(t.detach().cpu().contiguous().numpy().tobytes())
    return int.from_bytes(sha.digest()[:6], "big")


def join(device: str) -> World:
    """The world torchrun launched this process into (WORLD_SIZE, RANK, LOCAL_RANK), its process group initialised
    from torchrun's rendezvous: gloo for training on CPUs, NCCL on CUDA. Without those variables, or with a single
    rank, one process and no process group."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size == 1:
        return World()
    world = World(int(os.environ["RANK"]), size, int(os.environ.get("LOCAL_RANK", "0")))
    if not dist.is_initialized():
        on_cuda = torch.device(device).type == "cuda"
        if on_cuda:
            torch.cuda.set_device(world.local_rank)
        dist.init_process_group("nccl" if on_cuda else "gloo")  # env://: MASTER_ADDR, MASTER_PORT from torchrun
    return world


def leave() -> None:
    """Tear the process group down once every rank is done with it, then end this rank's process with status 0 at
    once; in a single process, return. A rank that tore down while another was still in a collective could abort
    it. And what runs after, the interpreter's and libtorch's own teardown at exit, can abort a rank whose work is
    done and written ("terminate called without an active exception": a gloo thread still joinable when its owner
    is destroyed; about one torchrun in a hundred on a loaded 2-core machine), which torchrun then reports as a
    failed run: with nothing left to do, the rank skips it."""
    if not dist.is_initialized():
        return
    dist.barrier()
    dist.destroy_process_group()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
