"""Test-time adaptation settings, the one shape of them: what `POST /adapt` accepts, what `dmil evaluate` and
`dmil heldout` pass (`--adapt-*`), and what training records in the bundle spec as its defaults (`--adapt-*` of
`dmil train`). `check()` is their one validation. Also the error that bad input raises everywhere (`InputError`).
Needs no torch: configs and the server's request parsing import it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from dmil_deploy.options import option

BACKENDS = ("numpy", "onnxruntime", "torch")  # how an adapted policy computes actions (a server setting)
# AdaptSettings.levels -> (adapt the high level, adapt the sub-skills); None: the variant's, as the spec records.
ADAPT_LEVELS = {"both": (True, True), "high": (True, False), "low": (False, True)}
# How a hierarchy conditioned on a future state (data/future.py) picks, of the demonstrations it adapted on, the one
# its condition is looked up in (with one demonstration they are the same). The spec's conditioning.select is the
# bundle's default: "episode" for new bundles (chosen on the Kitchen validation splits,
# experiments/kitchen-validation/README.md); a spec written before select was recorded looks up by step.
LOOKUP_SELECT = {
    "step": "the demonstration whose state is nearest at this step",
    "episode": "the demonstration whose states have been nearest over the episode so far (the sum of the distances)",
}
DEFAULT_LOOKUP = "episode"


def spec_lookup(conditioning: dict[str, Any]) -> str:
    """The select a spec's `conditioning` records ("step" where it records none: a bundle from before)."""
    return conditioning.get("select", "step")


class InputError(ValueError):
    """Bad input (an observation, a demonstration, a setting). `code` is machine-readable (bad_size, ...)."""

    def __init__(self, code: str, detail: str) -> None:
        super().__init__(detail)
        self.code, self.detail = code, detail

    def __reduce__(self):  # raised in an adaptation worker, it crosses back to the server as it was
        return (InputError, (self.code, self.detail))


def _is_int(v: Any) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _f(help: str, **meta: Any) -> Any:
    return option(None, help, **meta)


@dataclass
class AdaptSettings:
    """Test-time adaptation: HI then LI on the k demonstrations, repeated `steps` times (plain SGD). A value left
    out (None) is the bundle's default (what training recorded in its spec)."""

    MAX_STEPS: ClassVar[int] = 2000
    MAX_LR: ClassVar[float] = 1.0
    SEED_LIMIT: ClassVar[int] = 2**31
    MAX_GENERATE: ClassVar[int] = 32
    MAX_RETRIEVE: ClassVar[int] = 512

    steps: int | None = _f("HI+LI repetitions on the demonstrations")
    lr: float | None = _f("SGD learning rate of test-time adaptation")
    seed: int | None = _f("seed of test-time adaptation")
    levels: str | None = _f("which levels adaptation changes (default: the variant's)", choices=list(ADAPT_LEVELS))
    clip_actions: bool | None = _f("clip demonstration actions outside the bounds, with a warning (default: refuse)")
    generate: int | None = _f(
        "demonstrations generated from each one given, at new object and goal positions, added to the adaptation "
        "batch (deploy/generate.py; an embodiment that declares its frames; default 0: none)"
    )

    retrieve: int | None = _f(
        "segments of the bundle's training data retrieved per demonstration given (the nearest to it, "
        "deploy/retrieval.py; a bundle exported with --retrieval-index; default 0: none)"
    )
    retrieve_weight: float | None = _f(
        "with retrieve: what a retrieved step weighs in the losses against a given one's 1 (default 0.5)"
    )
    window: int | None = _f(
        "adapt on the demonstrations cut into windows of this many steps, as meta-training's segments are (default: "
        "the bundle's adaptation.window; whole where it records none)"
    )
    lookup: str | None = _f(
        "a future-conditioned bundle: which demonstration the condition is looked up in, 'step' (the nearest at "
        "each step) or 'episode' (the nearest over the episode so far); default: the bundle's",
        choices=list(LOOKUP_SELECT),
    )

    def check(self) -> AdaptSettings:
        """Raise InputError("bad_settings") on a value outside its bounds; returns self."""
        for name, low, high in (("steps", 0, self.MAX_STEPS), ("generate", 0, self.MAX_GENERATE),
                                ("retrieve", 0, self.MAX_RETRIEVE), ("window", 2, self.MAX_STEPS)):  # fmt: skip
            value = getattr(self, name)
            if value is not None and not (_is_int(value) and low <= value <= high):
                raise InputError("bad_settings", f"{name} must be an integer in [{low}, {high}] (got {value!r})")
        if self.lr is not None and not (_is_number(self.lr) and 0 < self.lr <= self.MAX_LR):
            raise InputError("bad_settings", f"lr must be a number in (0, {self.MAX_LR:g}] (got {self.lr!r})")
        if self.seed is not None and not (_is_int(self.seed) and 0 <= self.seed < self.SEED_LIMIT):
            raise InputError("bad_settings", f"seed must be an integer in [0, 2^31) (got {self.seed!r})")
        weight = self.retrieve_weight
        if weight is not None and not (_is_number(weight) and 0 < weight <= 1):
            raise InputError("bad_settings", f"retrieve_weight must be a number in (0, 1] (got {weight!r})")
        if self.levels is not None and self.levels not in ADAPT_LEVELS:
            raise InputError("bad_settings", f"levels must be 'both', 'high' or 'low' (got {self.levels!r})")
        if self.lookup is not None and self.lookup not in LOOKUP_SELECT:
            raise InputError("bad_settings", f"lookup must be 'step' or 'episode' (got {self.lookup!r})")
        if self.clip_actions is not None and not isinstance(self.clip_actions, bool):
            raise InputError("bad_settings", f"clip_actions must be true or false (got {self.clip_actions!r})")
        return self

    def given(self) -> dict[str, Any]:
        """The values that were set (not None)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}

    @classmethod
    def of(cls, value: AdaptSettings | dict[str, Any] | None) -> AdaptSettings:
        """Settings from settings, a dict of them (a config file, a recorded result) or None (all defaults)."""
        if isinstance(value, cls):
            return value
        value = value or {}
        unknown = set(value) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise InputError("bad_settings", f"unknown adaptation settings {sorted(unknown)}")
        return cls(**value)


def adapt_option(help: str) -> Any:
    """A config's `adapt` field: AdaptSettings, every value left out by default."""
    return option(factory=AdaptSettings, help=help)


def check_backend(backend: str) -> str:
    if backend != "auto" and backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose auto or one of {BACKENDS}")
    return backend
