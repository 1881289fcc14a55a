"""The flight recorder's finished episodes on disk, `<record dir>/<robot_id>/<episode>.mcap` (one file each, whole:
dmil_deploy/data/recorded.py), indexed in memory oldest first: the disk budget and the per-robot cap delete the
oldest, the routes list and read them. Episode names start with their UTC start time, so that names sort as time."""

from __future__ import annotations

import logging
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dmil_deploy.data.recorded import read_meta
from server.errors import ServerError
from server.robot import ROBOT_ID

log = logging.getLogger("dmil.server")
EPISODE = re.compile(r"[0-9]{8}T[0-9]{9}Z-[0-9]{4,9}")  # matched with fullmatch
SHOWN = ("started", "closed", "closed_by", "frames", "errors", "version", "bundle", "mark")  # of the metadata


def episode_name(started: float, n: int) -> str:
    """A new episode's name: its UTC start to the millisecond, then this process's count (for ties)."""
    return time.strftime("%Y%m%dT%H%M%S", time.gmtime(started)) + f"{int(started * 1000) % 1000:03d}Z-{n:04d}"


@dataclass
class EpisodeFile:
    robot_id: str
    episode: str
    bytes: int
    meta: dict[str, Any]

    def describe(self) -> dict[str, Any]:
        return {"episode": self.episode, "bytes": self.bytes, **{k: self.meta.get(k) for k in SHOWN}}


class Recordings:
    """The index of finished episode files; every change to it and to the files it names is under `lock`."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.lock = threading.Lock()
        self.by_robot: dict[str, list[EpisodeFile]] = {}
        self.total = 0  # bytes of every indexed file

    def scan(self) -> None:
        """Index what an earlier run left, removing the temporaries of episodes a crash interrupted (never whole).
        A directory that cannot be read is left for the first episode's write to fail on, counted: never a reason
        not to serve."""
        try:
            self._scan()
        except OSError as err:
            log.warning("recordings: %s cannot be read (%s); recording will stop at the first episode", self.root, err)

    def _scan(self) -> None:
        if not self.root.is_dir():
            return  # made when the first episode is written
        for robot_dir in sorted(p for p in self.root.iterdir() if p.is_dir() and ROBOT_ID.fullmatch(p.name)):
            for tmp in robot_dir.glob(".*.tmp"):
                tmp.unlink(missing_ok=True)
            for path in sorted(robot_dir.glob("*.mcap")):
                if not EPISODE.fullmatch(path.stem):
                    continue
                try:
                    self.add(EpisodeFile(robot_dir.name, path.stem, path.stat().st_size, read_meta(path)))
                except (OSError, ValueError) as err:  # another program's file, or one damaged since
                    log.warning("recordings: %s is not an episode this server can read (%s); left alone", path, err)

    def add(self, item: EpisodeFile) -> None:
        with self.lock:
            self.by_robot.setdefault(item.robot_id, []).append(item)
            self.total += item.bytes

    def listing(self, robot_id: str) -> list[dict[str, Any]]:
        with self.lock:
            return [e.describe() for e in self.by_robot.get(robot_id, [])]

    def path(self, robot_id: str, episode: str) -> Path:
        """The file of a listed episode (404 unknown_episode otherwise: no other path is ever read)."""
        with self.lock:
            if isinstance(episode, str) and any(e.episode == episode for e in self.by_robot.get(robot_id, [])):
                return self.root / robot_id / f"{episode}.mcap"
        raise ServerError(404, "unknown_episode", f"robot {robot_id!r} has no recorded episode {episode!r:.80}")

    def trim(self, robot_id: str, keep: int) -> int:
        """Delete the robot's oldest episodes beyond `keep`; returns how many."""
        with self.lock:
            episodes = self.by_robot.get(robot_id, [])
            drop = episodes[: max(0, len(episodes) - keep)]
            for item in drop:
                self._delete(item)
            return len(drop)

    def make_room(self, limit: int) -> int:
        """Delete the oldest episodes of any robot until the files hold at most `limit` bytes; returns how many."""
        deleted = 0
        with self.lock:
            while self.total > limit:
                oldest = min((e[0] for e in self.by_robot.values() if e), key=lambda e: e.episode, default=None)
                if oldest is None:
                    break
                self._delete(oldest)
                deleted += 1
        return deleted

    def _delete(self, item: EpisodeFile) -> None:
        self.by_robot[item.robot_id].remove(item)
        self.total -= item.bytes
        (self.root / item.robot_id / f"{item.episode}.mcap").unlink(missing_ok=True)
