"""Typed configuration: one place for every default of training and test-time adaptation."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from dmil_deploy.options import option
from dmil_deploy.settings import AdaptSettings


@dataclass(frozen=True)
class Variant:
    """A variant of the paper or one of its baselines, all run by the same code (algo/dmil.py).

    meta_high / meta_low: which level is adapted in the inner loop (and therefore meta-learned). A variant that
    fixes inner_steps = 0 is not meta-learned at all: it is trained multi-task and fine-tuned at test time."""

    label: str  # its row label in the result tables
    meta_high: bool
    meta_low: bool
    fixes: dict[str, int] = field(default_factory=dict)  # config fields it sets: K = 1, or no inner loop


# The registry, in the order of the result tables: DMIL, the baselines, then the ablations.
VARIANTS: dict[str, Variant] = {
    "dmil": Variant("DMIL", True, True),
    "maml-bc": Variant("MAML-BC", False, True, {"num_skills": 1}),  # monolithic MAML behaviour cloning
    "bc": Variant("multi-task BC + fine-tune", False, False, {"num_skills": 1, "inner_steps": 0}),
    "em": Variant("multi-task EM + fine-tune", False, False, {"inner_steps": 0}),  # multi-task EM over K skills
    "dmil-high": Variant("DMIL-High", True, False),  # sub-skills trained without inner-loop adaptation
    "dmil-low": Variant("DMIL-Low", False, True),  # high level trained without inner-loop adaptation
}


# Fields a variant may fix, with their default otherwise. Left out (None), the variant sets them; given
# explicitly (a flag or a keyword) and contradicting the variant, they raise.
FIXED_BY_VARIANT = {"num_skills": 3, "inner_steps": 1}


_f = option  # a field with its --help text next to its default


@dataclass(frozen=True)
class LossConfig:
    """What the level losses read: hard or soft EM, the soft labels' temperature, the continuity coefficient."""

    em: str = "hard"
    soft_temperature: float = 1.0
    continuity: float = 0.1

    @property
    def soft(self) -> bool:
        return self.em == "soft"


@dataclass(frozen=True)
class InnerLoop:
    """How the inner loop runs: HI then LI `steps` times with SGD at `lr`, on the levels it adapts.
    `create_graph` for second-order meta-gradients; `track=False` cuts the result from theta (test time);
    `max_norm` (test time) scales a gradient whose global norm exceeds it down to it, and leaves one that does not
    exactly as it is."""

    steps: int
    lr: float
    adapt_high: bool
    adapt_low: bool
    create_graph: bool
    track: bool = True
    max_norm: float | None = None


# Test-time adaptation defaults a bundle records when its training config leaves them out.
ADAPT_DEFAULTS = {"steps": 50, "lr": 0.01, "seed": 0}


@dataclass
class TrainConfig:
    """Meta-training of a DMIL hierarchy (Algorithm 1 of the paper)."""

    variant: str = _f("dmil", "the variant (the paper's method, a baseline or an ablation)", choices=list(VARIANTS))
    num_skills: int | None = _f(None, "K, the number of sub-skills (3; the variants maml-bc and bc fix it at 1)")
    hidden: int = _f(256, "width of every hidden layer of both levels")
    depth: int = _f(3, "hidden layers per network (the paper's '4-layer' MLP has 3)")
    tasks_per_step: int = _f(10, "tasks per meta-batch (m)")
    trajs_per_batch: int = _f(4, "trajectory segments in each of tau1..tau4")
    window: int = _f(100, "steps per trajectory segment")
    inner_demos: int = _f(
        0, "demonstrations of a task that tau1 and tau2 (the inner loop) draw from, as the test adapts on k; tau3 and "
        "tau4 then draw from its other ones (0: every batch from any demonstration)",
    )  # fmt: skip
    inner_generate: int = _f(
        0, "demonstrations generated from each of tau1 and tau2's k demonstrations at new object and goal positions "
        "(as adaptation's settings.generate makes them), which those batches then also draw from: meta-trained the "
        "way a test that generates adapts; needs --inner-demos k and an embodiment that declares frames (0: off)",
    )  # fmt: skip
    obs_differences: list[str] = option(
        factory=list, help="differences of observation slots the networks also see, PLUS-MINUS by slot name (e.g. "
        "obj1_pos-hand_pos goal_pos-hand_pos obj1_pos-goal_pos: the object and goal relative to the hand), computed "
        "inside the model from the observation as the robot sends it; needs data that names its embodiment",
        commas=False,
    )  # fmt: skip
    randomize_untouched: bool = _f(
        False, "in every segment, the readings of each scene object its demonstration does not touch are drawn from "
        "elsewhere in the data (or the object's declared range), the actions unchanged: the networks learn that "
        "those readings do not bear on them; needs an embodiment that declares its objects",
    )  # fmt: skip
    future_horizon: int = _f(
        0, "H: both levels also take the state H steps ahead in the demonstration (its own in training and "
        "adaptation; while acting, looked up in the demonstration adapted on: the state H steps after the one "
        "nearest the current state); 0: off",
    )  # fmt: skip
    future_slots: list[str] = option(
        factory=list, help="the observation slots of that future state (default: every slot); needs data that "
        "names its embodiment", commas=False,
    )  # fmt: skip
    inner_steps: int | None = _f(
        None, "HI+LI repetitions in the inner loop (1; bc and em fix it at 0: no meta-learning)"
    )
    inner_lr: float = _f(5e-4, "alpha, the inner-loop SGD learning rate")
    outer_lr: float = _f(1e-4, "beta, the meta (Adam) learning rate")
    first_order: bool = _f(False, "first-order meta-gradients instead of second-order")
    continuity: float = _f(0.1, "coefficient of the differentiable continuity loss (0 = off)")
    em: str = _f("hard", "'hard' (argmin labels, argmax assignment) or 'soft' EM", choices=["hard", "soft"])
    soft_temperature: float = _f(1.0, "soft EM: labels = softmax(-mse / temperature)")
    steps: int = _f(2000, "meta-steps in total")
    seed: int = _f(0, "seed of initialisation and batch sampling")
    device: str = _f("cpu", "torch device, e.g. cpu or cuda")
    log_every: int = _f(10, "meta-steps between rows of train_log.csv")
    checkpoint_every: int = _f(200, "meta-steps between checkpoints")
    adapt: AdaptSettings = field(
        default_factory=lambda: AdaptSettings(**ADAPT_DEFAULTS),
        metadata={"help": "test-time adaptation defaults, recorded in the bundle spec"},
    )

    def __post_init__(self) -> None:
        given = AdaptSettings.of(self.adapt).check()
        self.adapt = dataclasses.replace(given, **{k: v for k, v in ADAPT_DEFAULTS.items() if k not in given.given()})
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; choose one of {sorted(VARIANTS)}")
        if self.em not in ("hard", "soft"):
            raise ValueError(f"em must be 'hard' or 'soft', not {self.em!r}")
        for key, default in FIXED_BY_VARIANT.items():  # some variants are defined by K=1 or no inner loop
            fixed, given = VARIANTS[self.variant].fixes.get(key), getattr(self, key)
            if fixed is not None and given is not None and given != fixed:
                raise ValueError(
                    f"variant {self.variant!r} fixes {key}={fixed}, but {key}={given} was given: leave {key} out, "
                    "or choose another variant"
                )
            if given is None:
                setattr(self, key, default if fixed is None else fixed)
        if self.num_skills < 1 or self.depth < 1 or self.hidden < 1:
            raise ValueError("num_skills, depth and hidden must be positive")
        if self.inner_demos < 0:
            raise ValueError(f"inner_demos must be 0 (any demonstration) or a number of them, not {self.inner_demos}")
        if self.future_horizon < 0 or (self.future_slots and not self.future_horizon):
            raise ValueError("future_horizon must be a number of steps from 1 (0: off), and future_slots needs it")
        if self.inner_generate < 0 or (self.inner_generate and not self.inner_demos):
            raise ValueError("inner_generate needs inner_demos: the demonstrations of tau1 and tau2 it generates from")
        if self.inner_generate and (self.randomize_untouched or self.future_horizon):
            raise ValueError("inner_generate cannot be combined with randomize_untouched or future_horizon yet")

    @property
    def losses(self) -> LossConfig:
        return LossConfig(self.em, self.soft_temperature, self.continuity)

    @property
    def inner(self) -> InnerLoop:
        """Meta-training's inner loop: the meta-learned levels, second-order unless `first_order`."""
        return InnerLoop(self.inner_steps, self.inner_lr, self.meta_high, self.meta_low, not self.first_order)

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        return (self.hidden,) * self.depth

    @property
    def meta_high(self) -> bool:
        return VARIANTS[self.variant].meta_high and self.num_skills > 1

    @property
    def meta_low(self) -> bool:
        return VARIANTS[self.variant].meta_low

    @property
    def is_meta(self) -> bool:
        return self.inner_steps > 0

    @property
    def adapt_high(self) -> bool:
        """Which level few-shot adaptation changes: the meta-learned ones, or both for the non-meta baselines."""
        return self.num_skills > 1 and (self.meta_high or not self.is_meta)

    @property
    def adapt_low(self) -> bool:
        return self.meta_low or not self.is_meta

    def to_dict(self) -> dict[str, Any]:
        # the adaptation settings left at None are left out: a bundle's training config then reads as it did before
        # they existed, for servers of earlier versions
        return {**dataclasses.asdict(self), "adapt": self.adapt.given()}

    @classmethod
    def from_dict(cls, data: dict[str, Any], ignore_unknown: bool = False) -> TrainConfig:
        """The config from `to_dict()`'s output. Unknown keys raise (a checkpoint resumes exactly what it says)
        unless `ignore_unknown` (a bundle's training config is provenance: one written by a newer version, with
        options this one does not know, still loads)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown and not ignore_unknown:
            raise ValueError(f"unknown config keys: {sorted(unknown)}")
        values = {k: v for k, v in data.items() if k in known}
        if ignore_unknown and isinstance(values.get("adapt"), dict):  # and inside the adaptation settings
            names = {f.name for f in dataclasses.fields(AdaptSettings)}
            values["adapt"] = {k: v for k, v in values["adapt"].items() if k in names}
        return cls(**values)


PRESETS: dict[str, dict[str, Any]] = {
    # The paper's sizes (appendix hyper-parameter table): a GPU job.
    "paper": {"hidden": 512, "depth": 3, "trajs_per_batch": 16, "inner_steps": 3, "inner_lr": 5e-4, "outer_lr": 1e-4},
    # Sized for a 2-core CPU: ~0.38 s per meta-step with 2 threads (benchmarks/meta_step.py), so 3000 steps on
    # ML10 are ~19 min. The inner/outer/adaptation learning rates are the ones docs/results/metaworld.md reports.
    "cpu": {
        "hidden": 256,
        "depth": 3,
        "trajs_per_batch": 4,
        "inner_steps": 1,
        "inner_lr": 0.05,
        "outer_lr": 1e-3,
        "steps": 3000,
        "checkpoint_every": 100,
        "log_every": 25,
        "adapt": {"steps": 50, "lr": 0.05},
    },
    # The synthetic point-mass family (dmil_deploy/envs/synthetic.py): small networks, a strong inner loop.
    "synthetic": {
        "hidden": 64,
        "depth": 2,
        "tasks_per_step": 6,
        "trajs_per_batch": 4,
        "window": 30,
        "inner_steps": 3,
        "inner_lr": 0.3,
        "outer_lr": 3e-3,
        "steps": 1000,
        "log_every": 50,
        "adapt": {"steps": 30, "lr": 0.1},
    },
}


def make_config(preset: str = "cpu", **overrides: Any) -> TrainConfig:
    """A preset with some fields overridden; `adapt` overrides merge into the preset's adaptation settings."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    variant = overrides.get("variant", PRESETS[preset].get("variant", "dmil"))
    # a preset's value of a field the variant fixes is not an explicit choice: the variant decides
    fixed = VARIANTS[variant].fixes if variant in VARIANTS else {}
    preset_values = {k: v for k, v in PRESETS[preset].items() if k not in fixed}
    values = {**preset_values, **overrides}
    if isinstance(overrides.get("adapt"), dict):
        values["adapt"] = {**PRESETS[preset].get("adapt", {}), **overrides["adapt"]}
    return TrainConfig(**values)
