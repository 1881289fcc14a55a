"""`dmil-sim`: simulated arms that stand in for hardware, driven only over HTTP and Zenoh."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from dmil_deploy.envs.registry import SIMULATORS, simulator
from sim_clients.runner import SimConfig, run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dmil-sim",
        description="Record a demonstration with the scripted expert, POST it to /adapt, then run closed-loop "
        "episodes in which every action comes from an act query to dmil-server.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "env", choices=list(SIMULATORS), help="; ".join(f"{s.name}: {s.description}" for s in SIMULATORS.values())
    )
    p.add_argument("--task", required=True, help="e.g. drawer-open-v3")
    p.add_argument("--robot-id", required=True)
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--model", default=None, help="model name on the server (default: the only one)")
    p.add_argument("--shots", type=int, default=1, help="demonstrations to adapt on")
    p.add_argument("--server", default=os.environ.get("DMIL_SERVER", "http://127.0.0.1:8000"))
    p.add_argument("--zenoh", default=os.environ.get("DMIL_ZENOH", "tcp/127.0.0.1:7447"), help="Zenoh endpoint")
    p.add_argument("--token-file", default=None, help="API token file (or set DMIL_TOKEN)")
    p.add_argument("--unpaced", action="store_true", help="as fast as the server answers (for evaluation)")
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--out", default="sim-out", help="where skill sequences (JSON, PNG) and reports go")
    p.add_argument("--seed", type=int, default=0, help="which demo/episode seeds to draw")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    token = Path(args.token_file).read_text().strip() if args.token_file else os.environ.get("DMIL_TOKEN")
    cfg = SimConfig(
        args.env,
        args.task,
        args.robot_id,
        args.episodes,
        args.model,
        args.shots,
        args.server,
        args.zenoh,
        token,
        not args.unpaced,
        args.max_steps,
        args.out,
        args.seed,
    )
    report = run(cfg, simulator(args.env).make_adapter)
    print(report.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
