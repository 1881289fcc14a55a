"""The one episode loop (`run_episode`: seeded reset, step, success, optional action noise and pacing) and the seed
ranges, shared by demonstration collection, few-shot evaluation and the simulated arms. Needs only numpy.

Seeds come from fixed, disjoint ranges per role, recorded with every episode:

    train    [0, 1_000_000)           meta-training demonstrations
    fewshot  [1_000_000, 2_000_000)   the k demonstrations of few-shot adaptation
    eval     [2_000_000, 3_000_000)   evaluation episodes (no demonstrations stored)
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from dmil_deploy.envs.base import EnvAdapter
from dmil_deploy.policy_interface import Policy

SEED_BASE = {"train": 0, "fewshot": 1_000_000, "eval": 2_000_000}
SEED_RANGE = 1_000_000
SEED_BLOCK = 1_000  # seeds reserved per block: a collection chunk, or one `--seed` of the simulated arms
DEMO_NOISE = 0.1  # std of the Gaussian noise on the expert's executed actions while it demonstrates
DEMO_TRIM = 10  # steps a demonstration keeps after its first success


@dataclass
class Episode:
    seed: int
    observations: list[np.ndarray] = field(default_factory=list)  # the observation each action was chosen on
    actions: list[np.ndarray] = field(default_factory=list)  # the policy's actions (before any noise)
    skills: list[int] = field(default_factory=list)
    first_success: int = -1  # step of the first success, -1 if none
    score: dict[str, float] = field(default_factory=dict)  # the adapter's measures at the end (EnvAdapter.score)

    @property
    def success(self) -> bool:
        return self.first_success >= 0

    @property
    def steps(self) -> int:
        return len(self.actions)

    @property
    def demonstrates(self) -> bool:
        """A demonstration must succeed without moving what its task does not name."""
        return self.success and not self.score.get("disturbed", 0)

    def demo(self):
        """This episode as a demonstration (the clean actions), with its seed and first success."""
        from dmil_deploy.data.demos import Demo

        info = {"seed": self.seed, "success_step": self.first_success}
        return Demo(np.array(self.observations), np.array(self.actions), info)


class ExpertPolicy:
    """The adapter's scripted expert as a policy (it has no sub-skills)."""

    def __init__(self, adapter: EnvAdapter) -> None:
        self.adapter = adapter

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, int]:
        return self.adapter.expert_action(obs), -1

    def reset(self) -> None:
        pass  # the adapter's reset clears its expert's state


def run_episode(
    adapter: EnvAdapter,
    policy: Policy,
    seed: int,
    max_steps: int | None = None,
    noise: float | None = None,
    trim: int = 0,
    period_s: float | None = None,
) -> Episode:
    """One closed-loop episode from the variation `seed`, at most `max_steps` (and the adapter's limit) steps.

    noise: executed action = action + N(0, noise^2) drawn from `seed`, clipped to the bounds (None: the action as
    the policy gave it). The episode ends `trim` steps after the first success. period_s: pace the steps at this
    period (a real robot's control rate)."""
    rng = np.random.default_rng(seed)
    policy.reset()
    obs = adapter.reset(seed)
    limit = adapter.max_steps if max_steps is None else min(max_steps, adapter.max_steps)
    episode, next_t = Episode(seed), time.perf_counter()
    for t in range(limit):
        action, skill = policy.act(obs)
        executed = action
        if noise is not None:
            noisy = action + noise * rng.standard_normal(action.shape)
            executed = np.clip(noisy, adapter.act_low, adapter.act_high).astype(np.float32)
        episode.observations.append(obs)
        episode.actions.append(action)
        episode.skills.append(int(skill))
        obs, success = adapter.step(executed)
        if success and episode.first_success < 0:
            episode.first_success = t
        if episode.first_success >= 0 and t >= episode.first_success + trim:
            break
        if period_s:
            next_t += period_s
            time.sleep(max(0.0, next_t - time.perf_counter()))
    episode.score = adapter.score()
    return episode


def expert_demos(
    adapter: EnvAdapter, seeds: range, count: int, noise: float = DEMO_NOISE, trim: int = DEMO_TRIM
) -> tuple[list, int, int]:
    """Up to `count` expert demonstrations (`Episode.demonstrates`) from `seeds`, in order: (demos, attempts, steps
    taken)."""
    expert, demos, attempts, steps = ExpertPolicy(adapter), [], 0, 0
    for seed in seeds:
        episode = run_episode(adapter, expert, seed, noise=noise, trim=trim)
        attempts, steps = attempts + 1, steps + episode.steps
        if episode.demonstrates:
            demos.append(episode.demo())
            if len(demos) == count:
                break
    return demos, attempts, steps


def fewshot_demos(adapter: EnvAdapter, count: int, block: int = 0) -> list:
    """`count` demonstrations for few-shot adaptation, from the fewshot seed range's `block`-th block (what a person
    teleoperating the robot would record; the simulated arms' `--seed`)."""
    start = SEED_BASE["fewshot"] + SEED_BLOCK * block
    demos, attempts, _ = expert_demos(adapter, range(start, start + SEED_BLOCK), count)
    if len(demos) < count:
        raise RuntimeError(f"{adapter.task}: the expert succeeded {len(demos)} times in {attempts} attempts")
    return demos


def eval_seed(episode: int, block: int = 0) -> int:
    """The seed of evaluation episode `episode` in the eval range's `block`-th block."""
    return SEED_BASE["eval"] + SEED_BLOCK * block + episode
