"""`dmil-sim`: simulated arms that stand in for hardware, driven only over HTTP and Zenoh. Its options are
`SimConfig`'s fields (the package's one CLI mechanism, `cli_args`)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from dmil_deploy.cli_args import add_options, build
from dmil_deploy.embodiments import EmbodimentMismatch
from dmil_deploy.envs.registry import SIMULATORS, simulator

from .runner import SimConfig, run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dmil-sim",
        description="Record a demonstration with the scripted expert, POST it to /adapt, then run closed-loop "
        "episodes in which every action comes from an act query to dmil-server. Simulators: "
        + "; ".join(f"{s.name}: {s.description}" for s in SIMULATORS.values()),
    )
    add_options(p, SimConfig, skip=("token",))
    p.add_argument("--token-file", default=None, help="API token file (or set DMIL_TOKEN)")
    p.add_argument(
        "--unpaced", dest="paced", action="store_const", const=False, default=None, help="the same as --no-paced"
    )
    return p


def command(sim: str, server: str, zenoh: str, out: str | Path, **options: object) -> list[str]:
    """The command line that runs `dmil-sim SIM` against a server in a child process, with this interpreter:
    `options` are SimConfig fields (`task="Lift", robot_id="arm-1", episodes=2`)."""
    argv = [sys.executable, "-m", "sim_clients.cli", sim, "--server", server, "--zenoh", zenoh, "--out", str(out)]
    for name, value in options.items():
        argv += [f"--{name.replace('_', '-')}", str(value)]
    return argv


def parse_config(argv: list[str] | None = None) -> SimConfig:
    args = build_parser().parse_args(argv)
    for name in ("task", "robot_id"):
        if getattr(args, name) is None:
            raise SystemExit(f"dmil-sim: --{name.replace('_', '-')} is required")
    token = Path(args.token_file).read_text().strip() if args.token_file else os.environ.get("DMIL_TOKEN")
    return build(SimConfig, args, token=token)


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(argv)
    try:
        report = run(cfg, simulator(cfg.env).make_adapter)
    except EmbodimentMismatch as err:
        print(f"dmil-sim: {err}", file=sys.stderr)
        return 2
    print(report.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
