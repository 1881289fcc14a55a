"""`dmil-server`: load bundles, open Zenoh, serve HTTP on uvicorn. Every option has an environment variable
(`DMIL_*`); the options are `ServerOptions`' fields, parsed by the package's one CLI mechanism (`cli_args`)."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from dmil_deploy.cli_args import add_options, build
from dmil_deploy.options import option
from dmil_deploy.settings import BACKENDS

DEFAULT_ZENOH_LISTEN = "tcp/127.0.0.1:7447"


@dataclass
class ServerOptions:
    """What dmil-server serves, where, and how"""

    bundle: list[str] = option(
        factory=list, help="bundles to load, PATH or NAME=PATH (space-separated, or the flag repeated)",
        env="DMIL_BUNDLES",
    )  # fmt: skip
    embodiment: list[str] = option(
        factory=list, help="embodiment files of your robots (docs/embodiments.md): a bundle naming one is checked "
        "against its file's layout, as bundles of the built-in robots are (space-separated, or the flag repeated)",
        env="DMIL_EMBODIMENTS",
    )  # fmt: skip
    bundle_dir: str | None = option(
        None, "a directory of bundle directories that POST /v2/repository/models/NAME/load loads from (by name, or "
        "the path given); the server then also starts with no --bundle", env="DMIL_BUNDLE_DIR",
    )  # fmt: skip
    host: str = option("127.0.0.1", "HTTP host", env="DMIL_HOST")
    port: int = option(8000, "HTTP port", env="DMIL_PORT")
    state_dir: str = option("dmil-state", "where robots and their adapted versions persist", env="DMIL_STATE_DIR")
    keep_versions: int = option(5, "adapted versions kept per robot", env="DMIL_KEEP_VERSIONS")
    max_body_mb: float = option(64.0, "largest accepted request body in MiB", env="DMIL_MAX_BODY_MB")
    body_timeout_s: float = option(
        10.0, "longest wait for the next chunk of a request body before answering 408", env="DMIL_BODY_TIMEOUT_S"
    )
    body_deadline_s: float = option(
        300.0, "longest time a whole request body may take before answering 408 body_too_slow (a client sending a "
        "byte per --body-timeout-s cannot hold a request longer; 300 s: 64 MiB at 2 Mbit/s)",
        env="DMIL_BODY_DEADLINE_S",
    )  # fmt: skip
    backend: str = option(
        "numpy", "how policies compute actions (the same backend for every robot and after a restart; auto: the "
        "fastest, measured at each install)",
        env="DMIL_BACKEND", choices=["auto", *BACKENDS],
    )  # fmt: skip
    adapt_threads: int = option(
        1, "torch threads of the adaptation worker (1 leaves the other cores to act replies; another count can end "
        "an adaptation differently in the last bits, since the order of float sums changes)", env="DMIL_ADAPT_THREADS",
    )  # fmt: skip
    reads: str = option(
        "open", "who may query a robot's act and spec: anyone (open), or only a client signing its queries with the "
        "robot's reply key (robots; wildcard queries refused)", env="DMIL_READS", choices=["open", "robots"],
    )  # fmt: skip
    server_id: str | None = option(
        None, "this server's name on the Zenoh network, [A-Za-z0-9_-]{1,64}: the fleet listing and the 409 "
        "owned_elsewhere name it (none given: a random one)", env="DMIL_SERVER_ID",
    )  # fmt: skip
    zenoh_mode: str = option(
        "peer", "Zenoh mode (client, with --zenoh-connect: through a dmil-router shared with other servers)",
        env="DMIL_ZENOH_MODE", choices=["peer", "client", "router"],
    )  # fmt: skip
    zenoh_listen: list[str] = option(
        factory=list, help=f"Zenoh listen endpoints (none given: {DEFAULT_ZENOH_LISTEN})", env="DMIL_ZENOH_LISTEN"
    )
    zenoh_connect: list[str] = option(factory=list, help="Zenoh endpoints to connect to", env="DMIL_ZENOH_CONNECT")
    zenoh_config: str | None = option(
        None, "a Zenoh JSON5 config file (TLS, authentication); replaces the three options above",
        env="DMIL_ZENOH_CONFIG",
    )  # fmt: skip
    token_file: str | None = option(
        None, "file holding the API bearer token (or set DMIL_TOKEN)", env="DMIL_TOKEN_FILE"
    )
    insecure: bool = option(
        False, "run WITHOUT a token: anyone who reaches the port can adapt, stop or delete robots",
        env="DMIL_INSECURE",
    )  # fmt: skip
    max_action_delta: str | None = option(
        None, "limit each served action's change from the robot's last one: X on every motion channel (grippers not "
        "limited), or X1,X2,... one per action channel (inf: not limited); none given: no limit (docs/deployment.md, "
        "Safety)", env="DMIL_MAX_ACTION_DELTA",
    )  # fmt: skip
    record: bool = option(
        False, "record every robot's acts (the flight recorder: docs/deployment.md, Recording); without it, POST "
        "/robots/ID/record turns a robot's recording on", env="DMIL_RECORD",
    )  # fmt: skip
    record_dir: str | None = option(
        None, "where recorded episodes go, one directory per robot (default: STATE_DIR/recordings)",
        env="DMIL_RECORD_DIR",
    )  # fmt: skip
    record_max_gb: float = option(
        10.0, "disk budget of the recordings in GiB: the oldest episodes are deleted first; an episode alone over "
        "it stops recording", env="DMIL_RECORD_MAX_GB",
    )  # fmt: skip
    record_max_episodes: int = option(
        500, "recorded episodes kept per robot (the oldest deleted first)", env="DMIL_RECORD_MAX_EPISODES"
    )
    record_idle_s: float = option(
        5.0, "a recorded episode closes after this many seconds without an act", env="DMIL_RECORD_IDLE_S"
    )
    log_level: str = option("info", "log level", env="DMIL_LOG_LEVEL", choices=["debug", "info", "warning", "error"])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dmil-server",
        description="The DMIL policy server: POST /adapt with one demonstration, then robots query actions over "
        "Zenoh (dmil/@v1/robots/<id>/act). Protocol: docs/protocol.md. OpenAPI: http://HOST:PORT/docs.",
    )
    add_options(p, ServerOptions, title="options (each flag, when left out, reads its environment variable)")
    return p


def parse_options(argv: list[str] | None = None) -> ServerOptions:
    return build(ServerOptions, build_parser().parse_args(argv))


def register_embodiments(paths: list[str]) -> None:
    from dmil_deploy.embodiments import EmbodimentFileError, load_embodiment, register

    for path in paths:
        try:
            register(load_embodiment(path))
        except EmbodimentFileError as err:
            raise SystemExit(f"dmil-server: --embodiment: {err}") from err


def parse_bundles(items: list[str]):
    from dmil_deploy.deploy.bundle import BundleError, load_bundle

    bundles = {}
    for item in items:
        name, _, path = item.partition("=") if "=" in item else (None, "", item)
        try:
            bundle = load_bundle(path)
        except BundleError as err:
            raise SystemExit(f"dmil-server: cannot load bundle {path}: {err}") from err
        name = name or bundle.name
        if name in bundles:
            raise SystemExit(f"dmil-server: two bundles are named {name!r}; use NAME=PATH")
        bundle.spec["name"] = name
        bundles[name] = bundle
    return bundles


def read_token(args: ServerOptions, log: logging.Logger) -> str | None:
    token = os.environ.get("DMIL_TOKEN")
    if args.token_file:
        try:
            token = Path(args.token_file).read_text().strip()
        except OSError as err:
            raise SystemExit(f"dmil-server: cannot read --token-file {args.token_file}: {err}") from err
    if token:
        return token
    if not args.insecure:
        raise SystemExit(
            "dmil-server: no API token: pass --token-file FILE or set DMIL_TOKEN (or --insecure to run without one)"
        )
    log.warning("INSECURE: running without an API token; anyone who reaches the port can change robots")
    return None


def main(argv: list[str] | None = None) -> int:
    args = parse_options(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    log = logging.getLogger("dmil.server")
    token = read_token(args, log)
    if not args.bundle and not args.bundle_dir:
        raise SystemExit(
            "dmil-server: no bundle to serve: pass --bundle PATH (or NAME=PATH), or set DMIL_BUNDLES, or --bundle-dir"
        )
    if args.bundle_dir and not Path(args.bundle_dir).is_dir():
        raise SystemExit(f"dmil-server: --bundle-dir {args.bundle_dir} is not a directory")
    import uvicorn

    from server.app import create_app
    from server.rate_limit import RateLimit, parse_max_action_delta
    from server.registry import ROBOT_ID  # a server id is a key chunk like a robot id
    from server.settings import RecordSettings, ServerSettings, random_server_id

    if args.adapt_threads < 1:
        raise SystemExit(f"dmil-server: --adapt-threads must be at least 1 (got {args.adapt_threads})")
    if not args.body_timeout_s > 0 or not args.body_deadline_s > 0:
        raise SystemExit("dmil-server: --body-timeout-s and --body-deadline-s must be positive")
    if args.server_id is not None and not ROBOT_ID.fullmatch(args.server_id):
        raise SystemExit(f"dmil-server: --server-id {args.server_id!r} must match [A-Za-z0-9_-]{{1,64}}")
    register_embodiments(args.embodiment)
    bundles = parse_bundles(args.bundle)
    try:
        deltas = parse_max_action_delta(args.max_action_delta)
        rate_limit = RateLimit(deltas) if deltas else None
        if rate_limit is not None:
            rate_limit.check({name: b.spec for name, b in bundles.items()})
            log.info("served actions are rate-limited: --max-action-delta %s", args.max_action_delta)
    except ValueError as err:
        raise SystemExit(f"dmil-server: --max-action-delta: {err}") from err
    if not args.record_max_gb > 0 or args.record_max_episodes < 1 or not args.record_idle_s > 0:
        raise SystemExit("dmil-server: --record-max-gb, --record-idle-s and --record-max-episodes must be positive")
    record = RecordSettings(
        root=Path(args.record_dir) if args.record_dir else Path(args.state_dir) / "recordings",
        record_all=args.record, max_bytes=int(args.record_max_gb * 1024**3), max_episodes=args.record_max_episodes,
        idle_s=args.record_idle_s,
    )  # fmt: skip
    settings = ServerSettings(
        bundles=bundles,
        state_dir=Path(args.state_dir),
        token=token,
        zenoh_mode=args.zenoh_mode,
        zenoh_listen=args.zenoh_listen or ([] if args.zenoh_config or args.zenoh_connect else [DEFAULT_ZENOH_LISTEN]),
        zenoh_connect=args.zenoh_connect,
        zenoh_config_file=args.zenoh_config,
        keep_versions=args.keep_versions,
        max_body_bytes=int(args.max_body_mb * 1024 * 1024),
        body_timeout_s=args.body_timeout_s,
        body_deadline_s=args.body_deadline_s,
        backend=args.backend,
        adapt_threads=args.adapt_threads,
        reads=args.reads,
        server_id=args.server_id or random_server_id(),
        rate_limit=rate_limit,
        bundle_dir=Path(args.bundle_dir) if args.bundle_dir else None,
        record=record,
    )
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level=args.log_level.lower())
    return 0


if __name__ == "__main__":
    sys.exit(main())
