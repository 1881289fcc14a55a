"""What one test-time adaptation did (`deploy.adaptation.adapt`): its schedule, the demonstrations' size and
digest, the losses before and after, how the adapted high level uses the skills. The server returns it from
`POST /adapt` and keeps it in the robot's history; an adapted bundle records it in its provenance."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass
class AdaptationReport:
    steps: int
    lr: float
    seed: int
    demos: int
    demo_steps: int
    high_loss_before: float
    high_loss_after: float
    low_loss_before: float
    low_loss_after: float
    skill_usage: list[float]
    switch_rate: float
    wall_time_s: float
    demo_digest: str
    clipped_actions: int = 0
    levels: str = "variant"  # which levels were adapted: the variant's choice, or "both" / "high" / "low"
    # observation dimensions (names) where the demonstrations left the training range (within the limits)
    outside_training_range: list[str] = field(default_factory=list)
    # what `generate` added to the batch: per demonstration given, deploy/generate.py's record (count, phases, ...)
    generated: list[dict[str, Any]] = field(default_factory=list)
    # what `retrieve` added: segments of the bundle's index, their weight and their distances (deploy/retrieval.py)
    retrieved: dict[str, Any] | None = None
    # a future-conditioned hierarchy: how its lookup picks the demonstration (settings.LOOKUP_SELECT); None: not one
    lookup: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
