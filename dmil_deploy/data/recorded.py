"""A recorded episode (dmil-server's flight recorder, docs/deployment.md "Recording"): one MCAP file per episode,
written with the `mcap` package, one channel per stream, each message JSON under a JSON Schema (the encodings
Foxglove opens):

    /observation  {"seq", "values": [obs_dim floats]}       what the robot sent (seq: as the query had it, if any)
    /action       {"seq", "values": [act_dim floats], "stopped"}  what it was served (a hold action when stopped)
    /skill        {"seq", "skill", "version"}                the sub-skill and the version that served it
    /latency      {"seq", "compute_us"}                      the server's compute time of the reply
    /error        {"seq", "code"}                            a refused act query (no frame)

A message's log time is the server's clock when the query arrived; its MCAP sequence number is the frame's index,
the same on the four frame channels. The metadata record `dmil.episode` holds what the episode is of (robot,
model, bundle, embodiment, slot and action names, control rate, why it closed). float32 values survive JSON
exactly (each is a double's shortest repr), so a read-back episode is bit for bit what was served.

The file is written to a hidden temporary beside its name and renamed there only once finished and fsynced: a
crash leaves whole episode files and hidden temporaries, which the recorder removes at its next start."""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dmil_deploy.files import commit

FORMAT = "dmil-episode/1"
META = "dmil.episode"
FRAME_TOPICS = ("/observation", "/action", "/skill", "/latency")
_SEQ = {"description": "the query's seq, as the client sent it (absent: none, or not an integer)", "type": "integer"}
_VALUES = {"type": "array", "items": {"type": "number"}}
SCHEMAS: dict[str, dict[str, Any]] = {
    "/observation": {"seq": _SEQ, "values": _VALUES},
    "/action": {"seq": _SEQ, "values": _VALUES, "stopped": {"type": "boolean"}},
    "/skill": {"seq": _SEQ, "skill": {"type": "integer"}, "version": {"type": "integer"}},
    "/latency": {"seq": _SEQ, "compute_us": {"type": "number"}},
    "/error": {"seq": _SEQ, "code": {"type": "string"}},
}
TITLES = {"/observation": "dmil.Observation", "/action": "dmil.Action", "/skill": "dmil.Skill",
          "/latency": "dmil.Latency", "/error": "dmil.Error"}  # fmt: skip


def temporary(path: Path) -> Path:
    """Where an episode is written until it is finished."""
    return path.with_name(f".{path.name}.tmp")


def _schema(topic: str, names: list[str] | None) -> bytes:
    props = dict(SCHEMAS[topic])
    if names is not None and "values" in props:  # the slot's names, where a viewer can show them
        props["values"] = {**_VALUES, "description": "in order: " + ", ".join(names)}
    required = [k for k in props if k != "seq"]  # one plain type per field: what viewers read best
    schema = {"title": TITLES[topic], "type": "object", "properties": props, "required": required}
    return json.dumps(schema).encode()


class EpisodeWriter:
    """One episode's MCAP file, written as it goes (a chunk at a time) to its temporary; `finish` makes it whole
    under its name, `abort` removes it. Not thread-safe: one writer thread owns it."""

    def __init__(self, path: Path, obs_names: list[str] | None, act_names: list[str] | None,
                 chunk_bytes: int = 256 * 1024) -> None:  # fmt: skip
        from mcap.writer import Writer

        self.path, self.tmp = path, temporary(path)
        self.frames = self.errors = 0
        self.file = open(self.tmp, "wb")  # noqa: SIM115 (closed by finish or abort)
        try:
            self.mcap = Writer(self.file, chunk_size=chunk_bytes)
            self.mcap.start(profile="", library="dmil-server")
            self.channels = {}
            for topic in SCHEMAS:
                names = obs_names if topic == "/observation" else act_names if topic == "/action" else None
                schema = self.mcap.register_schema(TITLES[topic], "jsonschema", _schema(topic, names))
                self.channels[topic] = self.mcap.register_channel(topic, "json", schema)
        except BaseException:
            self.abort()
            raise

    @property
    def bytes(self) -> int:
        """What is on disk so far (the chunk being built is not)."""
        return self.file.tell()

    def _add(self, topic: str, t_ns: int, message: dict, sequence: int) -> None:
        data = json.dumps(message, allow_nan=False).encode()
        self.mcap.add_message(self.channels[topic], log_time=t_ns, data=data, publish_time=t_ns, sequence=sequence)

    def frame(self, t_ns: int, seq: int | None, obs: list, action: list, skill: int, version: int, stopped: bool,
              compute_us: float) -> None:  # fmt: skip
        n, head = self.frames, {} if seq is None else {"seq": seq}
        self._add("/observation", t_ns, {**head, "values": obs}, n)
        self._add("/action", t_ns, {**head, "values": action, "stopped": stopped}, n)
        self._add("/skill", t_ns, {**head, "skill": skill, "version": version}, n)
        self._add("/latency", t_ns, {**head, "compute_us": compute_us}, n)
        self.frames += 1

    def error(self, t_ns: int, seq: int | None, code: str) -> None:
        self._add("/error", t_ns, {**({} if seq is None else {"seq": seq}), "code": code}, self.errors)
        self.errors += 1

    def finish(self, meta: dict[str, Any]) -> int:
        """Write the metadata and the summary, fsync, rename into place; returns the file's size."""
        strings = {k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()}
        self.mcap.add_metadata(META, {"format": FORMAT, **strings})
        self.mcap.finish()
        self.file.flush()
        os.fsync(self.file.fileno())
        size = self.file.tell()
        self.file.close()
        commit(self.tmp, self.path)
        return size

    def abort(self) -> None:
        """Drop the episode: close and remove its temporary (quietly: the disk may be what failed)."""
        with contextlib.suppress(OSError):
            self.file.close()
        self.tmp.unlink(missing_ok=True)


@dataclass
class Episode:
    """A recorded episode as read back: its frames in order, its refused queries, its metadata."""

    meta: dict[str, Any]
    times: np.ndarray  # float64 (T,): seconds since the episode's first message
    observations: np.ndarray  # float32 (T, obs_dim)
    actions: np.ndarray  # float32 (T, act_dim): as served
    skills: np.ndarray  # int64 (T,)
    versions: np.ndarray  # int64 (T,)
    stopped: np.ndarray  # bool (T,)
    compute_us: np.ndarray  # float64 (T,)
    errors: list[tuple[float, str]] = field(default_factory=list)  # (seconds, code)

    def __len__(self) -> int:
        return len(self.times)


def read_meta(path: str | Path) -> dict[str, Any]:
    """An episode file's metadata (its summary section only: cheap), the JSON values decoded."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for record in make_reader(f).iter_metadata():
            if record.name == META:
                return {k: _value(v) for k, v in record.metadata.items()}
    raise ValueError(f"{path}: no {META} metadata; not an episode that dmil-server recorded")


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def read_episode(path: str | Path) -> Episode:
    """Read an episode file back with the `mcap` reader (ValueError if it is not one)."""
    from mcap.reader import make_reader

    streams: dict[str, dict[int, dict]] = {t: {} for t in FRAME_TOPICS}
    times: dict[int, int] = {}
    errors: list[tuple[int, str]] = []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            body = json.loads(message.data)
            if channel.topic == "/error":
                errors.append((message.log_time, str(body["code"])))
            elif channel.topic in streams:
                streams[channel.topic][message.sequence] = body
                times[message.sequence] = message.log_time
    meta = read_meta(path)
    order = sorted(times)
    if any(sorted(s) != order for s in streams.values()):
        raise ValueError(f"{path}: its frame channels do not hold the same frames")
    start = min([*times.values(), *(t for t, _ in errors)], default=0)
    obs, act, skill = streams["/observation"], streams["/action"], streams["/skill"]
    dims = (len(meta.get("obs_names") or []), len(meta.get("act_names") or []))
    return Episode(
        meta,
        np.array([(times[n] - start) / 1e9 for n in order], np.float64),
        np.array([obs[n]["values"] for n in order], np.float32).reshape(len(order), -1 if order else dims[0]),
        np.array([act[n]["values"] for n in order], np.float32).reshape(len(order), -1 if order else dims[1]),
        np.array([skill[n]["skill"] for n in order], np.int64),
        np.array([skill[n]["version"] for n in order], np.int64),
        np.array([act[n]["stopped"] for n in order], bool),
        np.array([streams["/latency"][n]["compute_us"] for n in order], np.float64),
        [((t - start) / 1e9, code) for t, code in sorted(errors)],
    )
