"""What one dmil-server serves and how (`dmil-server`'s options, server/cli.py, as the app takes them)."""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field
from pathlib import Path

from dmil_deploy.deploy.bundle import Bundle
from server.rate_limit import RateLimit


def random_server_id() -> str:
    """A server's id on the Zenoh network when it is given none."""
    return uuid.uuid4().hex[:12]


@dataclass(frozen=True)
class RecordSettings:
    root: Path
    record_all: bool = False  # --record: every robot records unless turned off
    max_bytes: int = 10 * 1024**3  # --record-max-gb
    max_episodes: int = 500  # per robot, --record-max-episodes
    idle_s: float = 5.0  # --record-idle-s
    max_frames: int = 60_000  # an episode closes at this many frames (10 minutes at 100 Hz)
    queue: int = 20_000  # frames waiting for the writer before new ones are dropped


@dataclass
class ServerSettings:
    bundles: dict[str, Bundle]
    state_dir: Path
    token: str | None  # None: insecure (explicitly asked for)
    zenoh_mode: str = "peer"
    zenoh_listen: list[str] = field(default_factory=list)
    zenoh_connect: list[str] = field(default_factory=list)
    zenoh_config_file: str | None = None
    keep_versions: int = 5
    max_body_bytes: int = 64 * 1024 * 1024
    body_timeout_s: float = 10.0  # the longest wait for the next chunk of a request body
    body_deadline_s: float = 300.0  # the longest time a whole request body may take
    server_id: str = field(default_factory=random_server_id)
    adapt_workers: int = 1
    adapt_threads: int = 1  # torch threads of each adaptation worker
    backend: str = "numpy"  # how policies compute actions: one of BACKENDS (the same after a restart), or auto
    reads: str = "open"  # who may query act / spec: anyone ("open") or only clients holding the reply key ("robots")
    rate_limit: RateLimit | None = None  # --max-action-delta: None serves the actions as the policies compute them
    bundle_dir: Path | None = None  # --bundle-dir: where POST /v2/repository/models/{name}/load finds bundles
    record: RecordSettings | None = None  # the flight recorder (--record, --record-dir, ...); None: records nothing
