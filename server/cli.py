"""`dmil-server`: load bundles, open Zenoh, serve HTTP on uvicorn. Every option has an environment variable."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

DEFAULT_ZENOH_LISTEN = "tcp/127.0.0.1:7447"


def env_list(name: str) -> list[str]:
    return [v for v in os.environ.get(name, "").split(",") if v.strip()]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dmil-server",
        description="The DMIL policy server: POST /adapt with one demonstration, then robots query actions over "
        "Zenoh (dmil/@v1/robots/<id>/act). Protocol: docs/protocol.md. OpenAPI: http://HOST:PORT/docs.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--bundle",
        action="append",
        default=env_list("DMIL_BUNDLES"),
        help="bundle to load, PATH or NAME=PATH; repeatable (env DMIL_BUNDLES, comma-separated)",
    )
    p.add_argument("--host", default=os.environ.get("DMIL_HOST", "127.0.0.1"), help="HTTP host (env DMIL_HOST)")
    p.add_argument(
        "--port", type=int, default=int(os.environ.get("DMIL_PORT", "8000")), help="HTTP port (env DMIL_PORT)"
    )
    p.add_argument(
        "--state-dir",
        default=os.environ.get("DMIL_STATE_DIR", "dmil-state"),
        help="where robots and their adapted versions persist (env DMIL_STATE_DIR)",
    )
    p.add_argument(
        "--keep-versions",
        type=int,
        default=int(os.environ.get("DMIL_KEEP_VERSIONS", "5")),
        help="adapted versions kept per robot (env DMIL_KEEP_VERSIONS)",
    )
    p.add_argument(
        "--max-body-mb",
        type=float,
        default=float(os.environ.get("DMIL_MAX_BODY_MB", "64")),
        help="largest accepted request body in MiB (env DMIL_MAX_BODY_MB)",
    )
    p.add_argument(
        "--body-timeout-s",
        type=float,
        default=float(os.environ.get("DMIL_BODY_TIMEOUT_S", "10")),
        help="longest wait for the next chunk of a request body before answering 408 (env DMIL_BODY_TIMEOUT_S)",
    )
    p.add_argument(
        "--zenoh-mode",
        default=os.environ.get("DMIL_ZENOH_MODE", "peer"),
        choices=["peer", "client", "router"],
        help="Zenoh mode (env DMIL_ZENOH_MODE)",
    )
    p.add_argument(
        "--zenoh-listen",
        action="append",
        default=env_list("DMIL_ZENOH_LISTEN"),
        help=f"Zenoh listen endpoint, repeatable (env DMIL_ZENOH_LISTEN; default {DEFAULT_ZENOH_LISTEN})",
    )
    p.add_argument(
        "--zenoh-connect",
        action="append",
        default=env_list("DMIL_ZENOH_CONNECT"),
        help="Zenoh endpoint to connect to, repeatable (env DMIL_ZENOH_CONNECT)",
    )
    p.add_argument(
        "--zenoh-config",
        default=os.environ.get("DMIL_ZENOH_CONFIG"),
        help="a Zenoh JSON5 config file (TLS, authentication); replaces the three options above "
        "(env DMIL_ZENOH_CONFIG)",
    )
    p.add_argument(
        "--token-file",
        default=os.environ.get("DMIL_TOKEN_FILE"),
        help="file holding the API bearer token (or set DMIL_TOKEN)",
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        default=os.environ.get("DMIL_INSECURE", "").lower() in ("1", "true", "yes"),
        help="run WITHOUT a token: anyone who reaches the port can adapt, stop or delete robots (env DMIL_INSECURE=1)",
    )
    p.add_argument("--log-level", default=os.environ.get("DMIL_LOG_LEVEL", "info"))
    return p


def parse_bundles(items: list[str]):
    from dmil_deploy.bundle import BundleError, load_bundle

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


def read_token(args: argparse.Namespace, log: logging.Logger) -> str | None:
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
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    log = logging.getLogger("dmil.server")
    token = read_token(args, log)
    if not args.bundle:
        raise SystemExit("dmil-server: no bundle to serve: pass --bundle PATH (or NAME=PATH), or set DMIL_BUNDLES")
    import uvicorn

    from .app import ServerSettings, create_app

    settings = ServerSettings(
        bundles=parse_bundles(args.bundle),
        state_dir=Path(args.state_dir),
        token=token,
        zenoh_mode=args.zenoh_mode,
        zenoh_listen=args.zenoh_listen or ([] if args.zenoh_config or args.zenoh_connect else [DEFAULT_ZENOH_LISTEN]),
        zenoh_connect=args.zenoh_connect,
        zenoh_config_file=args.zenoh_config,
        keep_versions=args.keep_versions,
        max_body_bytes=int(args.max_body_mb * 1024 * 1024),
        body_timeout_s=args.body_timeout_s,
    )
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level=args.log_level.lower())
    return 0


if __name__ == "__main__":
    sys.exit(main())
