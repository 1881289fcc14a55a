"""The closed-loop runner shared by every simulated arm: record a demo with the scripted expert (standing in for
a human teleoperating the robot), post it to /adapt, then drive the arm with `act` queries over Zenoh.

The arm talks to the server only through `ServerClient` (HTTP) and `ActClient` (Zenoh), exactly as a real robot
would. Episodes are paced at the environment's control period unless `paced=False`.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from dmil_deploy.client import ActClient, RemotePolicy, ServerClient, open_session
from dmil_deploy.embodiments import EMBODIMENTS
from dmil_deploy.envs.registry import SIMULATORS
from dmil_deploy.envs.rollout import Episode, eval_seed, fewshot_demos, run_episode
from dmil_deploy.options import option


@dataclass
class SimConfig:
    """One simulated arm: which task, which robot on which server, how many episodes"""

    env: str = option(help="the simulator", positional=True, choices=list(SIMULATORS))
    task: str = option(
        help="e.g. drawer-open-v3 (metaworld), Lift (robosuite), microwave,kettle,top-burner,light-switch (kitchen)"
    )
    robot_id: str = option(help="the robot's id on the server (registered by its first /adapt)")
    episodes: int = option(3, "closed-loop episodes after the adaptation")
    model: str | None = option(None, "model name on the server (default: the only one)")
    shots: int = option(1, "demonstrations to adapt on")
    server: str = option("http://127.0.0.1:8000", "the server's HTTP address", env="DMIL_SERVER")
    zenoh: str = option("tcp/127.0.0.1:7447", "Zenoh endpoint", env="DMIL_ZENOH")
    token: str | None = None  # the API token (the command reads it from --token-file or DMIL_TOKEN)
    paced: bool = option(True, "pace the steps at the control rate (--no-paced: as fast as the server answers)")
    max_steps: int = option(500, "episode limit")
    out: str = option("sim-out", "where skill sequences (JSON), episode pictures (PNG) and reports go")
    seed: int = option(0, "which block of demo and episode seeds to draw")


@dataclass
class SimReport:
    task: str
    robot_id: str
    model: str
    version: int
    successes: int
    episodes: int
    act_p50_us: float
    act_p99_us: float
    deadline_misses: int
    hold_actions: dict
    steps: list[int] = field(default_factory=list)
    skill_files: list[str] = field(default_factory=list)
    adapt_seconds: float = 0.0
    scores: list[dict] = field(default_factory=list)  # each episode's measures beyond success (EnvAdapter.score)

    def summary(self) -> str:
        verdict = (
            ""
            if self.successes == self.episodes
            else ("  (a 1-shot task does not always succeed)" if self.successes else "  (no episode succeeded)")
        )
        return (
            f"{self.task}: {self.successes}/{self.episodes} successes{verdict}; act latency p50 "
            f"{self.act_p50_us / 1000:.2f} ms, p99 {self.act_p99_us / 1000:.2f} ms; deadline misses "
            f"{self.deadline_misses}; skill sequences: {', '.join(self.skill_files)}"
        )


def run(cfg: SimConfig, make_adapter, progress=print) -> SimReport:
    adapter = make_adapter(cfg.task)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    embodiment = EMBODIMENTS[SIMULATORS[cfg.env].embodiment].key  # what this arm's observations are
    http = ServerClient(cfg.server, cfg.token)
    http.check_embodiment(embodiment, cfg.model, cfg.robot_id)
    # 1. The demonstration: the scripted expert stands in for a person teleoperating the robot.
    demos = fewshot_demos(adapter, cfg.shots, block=cfg.seed)
    start = time.perf_counter()
    result = http.adapt(cfg.robot_id, demos, model=cfg.model)
    adapt_s = time.perf_counter() - start
    progress(
        f"{cfg.task}: adapted robot {cfg.robot_id!r} on {len(demos)} demo(s) in {adapt_s:.1f} s "
        f"-> version {result['version']}"
    )
    # 2. Closed loop over Zenoh.
    session = open_session([cfg.zenoh])
    client = ActClient(session, cfg.robot_id, reply_key=result["reply_key"], embodiment=embodiment)
    period = 1.0 / client.spec["control_rate_hz"]
    policy = RemotePolicy(client, deadline_us=period * 1e6)
    successes, steps, files, scores = 0, [], [], []
    for ep in range(cfg.episodes):
        pacing = period if cfg.paced else None
        client.episode = ep  # the mark: a recording server closes an episode file where it changes
        episode = run_episode(adapter, policy, eval_seed(ep, block=cfg.seed), cfg.max_steps, period_s=pacing)
        successes += int(episode.success)
        steps.append(episode.steps)
        scores.append(episode.score)
        facts = f"robot {cfg.robot_id} · model {result['model']} v{result['version']} · {cfg.env} · episode {ep}"
        stem = out / f"{cfg.task}-{cfg.robot_id}-ep{ep}"
        files.append(str(write_episode(stem, cfg, episode, facts, client.spec)))
        verdict = "success" if episode.success else "failure"
        measures = "".join(f", {name} {value:g}" for name, value in episode.score.items())
        progress(f"  episode {ep + 1}/{cfg.episodes}: {verdict} in {episode.steps} steps{measures}")
    stats = client.stats
    report = SimReport(
        cfg.task,
        cfg.robot_id,
        result["model"],
        result["version"],
        successes,
        cfg.episodes,
        stats.percentile(50),
        stats.percentile(99),
        policy.late + sum(stats.misses.values()),
        dict(stats.misses),
        steps,
        files,
        adapt_s,
        scores,
    )
    client.close()
    session.close()
    adapter.close()
    (out / f"{cfg.task}-{cfg.robot_id}-report.json").write_text(json.dumps(asdict(report), indent=1))
    return report


def write_episode(stem: Path, cfg: SimConfig, episode: Episode, facts: str, spec: dict) -> Path:
    """The per-step skill sequence as JSON, and the episode's figure as a PNG (the one `dmil plot --episode` draws
    of a recorded episode: skill strip, observation and action traces, stage marks, outcome)."""
    from dmil_deploy.eval.plots import EpisodeTrace, draw_episode

    stem.with_suffix(".json").write_text(json.dumps(episode.skills))
    obs = np.asarray(episode.observations, np.float32).reshape(episode.steps, -1)
    outcome = f"success at step {episode.first_success}" if episode.success else f"failure ({episode.steps} steps)"
    trace = EpisodeTrace(
        cfg.task, facts, outcome, np.arange(episode.steps), np.asarray(episode.skills), obs,
        np.asarray(episode.actions, np.float32).reshape(episode.steps, -1), spec.get("obs_names"),
        spec.get("act_names"), [*SIMULATORS[cfg.env].stages(cfg.task, obs),
                                 *([(episode.first_success, "success")] if episode.success else [])], x_label="step",
    )  # fmt: skip
    return draw_episode(trace, stem.with_suffix(".png"))
