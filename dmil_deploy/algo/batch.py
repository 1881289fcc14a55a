"""The batch types of the algorithm: trajectory segments of one task (`Batch`) and Algorithm 1's four batches per
task (`TaskBatches`). Importing this needs no torch; the tensors are torch's."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch


@dataclass
class Batch:
    """Trajectory segments of one task, normalised: obs [B, L, obs], act [B, L, act], mask [B, L] (1 = real step;
    0 = padding; a value between: a step that weighs that much in the losses, e.g. a retrieved one)."""

    obs: torch.Tensor
    act: torch.Tensor
    mask: torch.Tensor

    @property
    def flat_obs(self) -> torch.Tensor:
        return self.obs.reshape(-1, self.obs.shape[-1])

    @property
    def flat_act(self) -> torch.Tensor:
        return self.act.reshape(-1, self.act.shape[-1])

    @property
    def flat_mask(self) -> torch.Tensor:
        return self.mask.reshape(-1)

    def joined(self, other: Batch) -> Batch:
        """This batch's rows, then `other`'s; the shorter rows padded (masked) to the longer's length."""
        import torch
        import torch.nn.functional as F

        length = max(self.mask.shape[1], other.mask.shape[1])

        def padded(t):  # [B, L, ...] -> [B, length, ...]
            extra = length - t.shape[1]
            return F.pad(t, (0, 0) * (t.dim() - 2) + (0, extra)) if extra else t

        parts = zip((self.obs, self.act, self.mask), (other.obs, other.act, other.mask), strict=True)
        return Batch(*(torch.cat([padded(a), padded(b)]) for a, b in parts))

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> Batch:
        return Batch(*(t.to(device=device, dtype=dtype or t.dtype) for t in (self.obs, self.act, self.mask)))


@dataclass
class TaskBatches:
    """tau1..tau4 of one task (Algorithm 1 samples four batches per task)."""

    tau1: Batch
    tau2: Batch
    tau3: Batch
    tau4: Batch
