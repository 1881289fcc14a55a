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


def option(p: argparse.ArgumentParser, flag: str, env: str, default, help: str, kind=str) -> None:
    """An option whose default comes from an environment variable when that is set."""
    raw = os.environ.get(env)
    p.add_argument(flag, type=kind, default=default if raw is None else kind(raw), help=f"{help} (env {env})")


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
    option(p, "--host", "DMIL_HOST", "127.0.0.1", "HTTP host")
    option(p, "--port", "DMIL_PORT", 8000, "HTTP port", int)
    option(p, "--state-dir", "DMIL_STATE_DIR", "dmil-state", "where robots and their adapted versions persist")
    option(p, "--keep-versions", "DMIL_KEEP_VERSIONS", 5, "adapted versions kept per robot", int)
    option(p, "--max-body-mb", "DMIL_MAX_BODY_MB", 64.0, "largest accepted request body in MiB", float)
    option(
        p, "--body-timeout-s", "DMIL_BODY_TIMEOUT_S", 10.0,
        "longest wait for the next chunk of a request body before answering 408", float,
    )  # fmt: skip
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
    option(
        p, "--zenoh-config", "DMIL_ZENOH_CONFIG", None,
        "a Zenoh JSON5 config file (TLS, authentication); replaces the three options above",
    )  # fmt: skip
    option(p, "--token-file", "DMIL_TOKEN_FILE", None, "file holding the API bearer token (or set DMIL_TOKEN)")
    p.add_argument(
        "--insecure",
        action="store_true",
        default=os.environ.get("DMIL_INSECURE", "").lower() in ("1", "true", "yes"),
        help="run WITHOUT a token: anyone who reaches the port can adapt, stop or delete robots (env DMIL_INSECURE=1)",
    )
    option(p, "--log-level", "DMIL_LOG_LEVEL", "info", "log level: debug, info, warning, error")
    return p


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

    from server.app import ServerSettings, create_app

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
