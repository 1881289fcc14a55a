"""`dmil-router`: the Zenoh router that several `dmil-server`s and their robots share (docs/deployment.md), and
`dmil-router --fleet`, the fleet listing (which servers are up, which server owns which robot).

The router is an ordinary Zenoh session in router mode: Zenoh's own routing, no code of ours on the act path.
`zenohd` (Zenoh's standalone router) does the same job where it can be installed. Needs eclipse-zenoh only.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from dataclasses import dataclass

from dmil_deploy.cli_args import add_options, build
from dmil_deploy.options import option
from dmil_deploy.protocol import DEFAULT_ENDPOINT, zenoh_config


@dataclass
class RouterOptions:
    """Where the router listens, and what it connects to"""

    listen: list[str] = option(
        factory=list, help=f"endpoints to listen on (none given: {DEFAULT_ENDPOINT})", env="DMIL_ROUTER_LISTEN"
    )
    connect: list[str] = option(
        factory=list, help="other routers to connect to (one router per lab network); with --fleet: the router to ask "
        f"(none given: {DEFAULT_ENDPOINT})", env="DMIL_ROUTER_CONNECT",
    )  # fmt: skip
    config: str | None = option(
        None, "a Zenoh JSON5 config file (TLS, authentication, access control); replaces --listen and --connect "
        "(its mode is set to router; with --fleet, to client)", env="DMIL_ROUTER_CONFIG",
    )  # fmt: skip
    fleet: bool = option(False, "print the fleet (the servers up, each robot's owner) and exit; run no router")
    timeout_s: float = option(2.0, "--fleet: the longest wait for the router's answer")


EXAMPLES = """examples:
  dmil-router --listen tcp/0.0.0.0:7447
  dmil-server --bundle bundles/panda --server-id lab-a --zenoh-mode client --zenoh-connect tcp/ROUTER:7447 \\
    --token-file token.txt
  dmil-router --fleet --connect tcp/ROUTER:7447
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dmil-router",
        description="A Zenoh router for a fleet of dmil-servers: start it first, then each server with "
        "--zenoh-mode client --zenoh-connect ENDPOINT and each robot connected to ENDPOINT. Each robot is served "
        "by the one server it is registered on; --fleet shows which. Runs until SIGINT or SIGTERM. Multicast "
        "scouting is off: sessions find each other through the router only. See docs/deployment.md.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_options(p, RouterOptions, title="options (each flag, when left out, reads its environment variable)")
    return p


def router_config(opts: RouterOptions):
    cfg = zenoh_config("router", opts.listen or [DEFAULT_ENDPOINT], opts.connect, opts.config)
    cfg.insert_json5("mode", '"router"')  # a config file's mode too: this command is a router
    return cfg


def listing_config(opts: RouterOptions):
    cfg = zenoh_config("client", connect=opts.connect or [DEFAULT_ENDPOINT], config_file=opts.config)
    cfg.insert_json5("mode", '"client"')  # ask through the router, without joining the network as a peer
    return cfg


def run_router(opts: RouterOptions) -> int:
    import zenoh

    cfg = router_config(opts)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = zenoh.open(cfg)
    try:
        print(f"dmil-router {session.zid()} listening on {cfg.get_json('listen/endpoints')}", flush=True)
        stop.wait()
    finally:
        session.close()
    return 0


def print_fleet(opts: RouterOptions) -> int:
    import zenoh

    from dmil_deploy.fleet import fleet

    with zenoh.open(listing_config(opts)) as session:
        print(fleet(session, opts.timeout_s).describe(), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    opts = build(RouterOptions, build_parser().parse_args(argv))
    return print_fleet(opts) if opts.fleet else run_router(opts)


if __name__ == "__main__":
    sys.exit(main())
