"""The `.npz` reader: the training format (`observations`/`actions` split at `episode_ends`, with optional `seeds`
and `success_steps`: dmil_deploy/data/format.py), or one or more `observations[_<i>]`/`actions[_<i>]` pairs.
Read member by member without pickle: each `.npy` header is checked against its member's size, and the members'
declared sizes against the budget, before anything is allocated (a zip bomb is refused without being inflated)."""

from __future__ import annotations

import io
import re
import zipfile
from pathlib import Path

import numpy as np

from dmil_deploy.data.demos import Demo
from dmil_deploy.data.readers.common import Budget, failures_as
from dmil_deploy.settings import InputError

KEY = re.compile(r"(observations|actions)(?:_([0-9]{1,4}))?\.npy", re.ASCII)
EPISODE_INFO = {"seeds": "seed", "success_steps": "success_step"}  # per-episode arrays -> Demo.info
CODE = "malformed_npz"


def read_npz(source: bytes | Path, where: str, budget: int | None = None, training: bool = False) -> list[Demo]:
    """The demonstrations of an .npz (bytes or a path); `training`: only the training format (episode_ends
    required). Raises InputError naming `where`."""
    with failures_as(CODE, where), zipfile.ZipFile(io.BytesIO(source) if isinstance(source, bytes) else source) as z:
        return _demos(z, where, Budget(budget, where), training)


def _demos(archive: zipfile.ZipFile, where: str, budget: Budget, training: bool) -> list[Demo]:
    members = {m.filename: m for m in archive.infolist()}
    budget.take(sum(m.file_size for m in members.values()), "the .npz")
    pairs = _pairs(members, where)
    if "episode_ends.npy" not in members:
        if training:
            raise InputError(CODE, f"{where}: no 'episode_ends' (a training task file holds one: docs/data-format.md)")
        return [_pair(archive, o, a, where, i) for i, o, a in pairs]
    if pairs[0][0] is not None:
        detail = f"{where}: 'episode_ends' splits 'observations'/'actions'; this one holds observations_<i>"
        raise InputError(CODE, detail)
    obs, act = (_npy(archive, m, where) for m in pairs[0][1:])
    if obs.ndim == 0 or act.ndim == 0 or len(obs) != len(act):
        detail = f"{where}: observations {obs.shape} and actions {act.shape} must have as many rows"
        raise InputError("bad_shape", detail)
    bounds = episode_bounds(_npy(archive, members["episode_ends.npy"], where), len(obs), where)
    info = {key: _episode_values(archive, members, name, len(bounds), where) for name, key in EPISODE_INFO.items()}
    return [
        Demo(obs[s:e], act[s:e], {k: int(v[j]) for k, v in info.items()}, where=f"{where}: episode {j} (rows {s}:{e})")
        for j, (s, e) in enumerate(bounds)
    ]


Pair = tuple[int | None, zipfile.ZipInfo, zipfile.ZipInfo]


def _pairs(members: dict[str, zipfile.ZipInfo], where: str) -> list[Pair]:
    """[(index or None, observations member, actions member)]: the unnumbered pair, else every numbered one."""
    keys = {}
    for name, member in members.items():
        match = KEY.fullmatch(name)
        if match:
            keys[(match[1], None if match[2] is None else int(match[2]))] = member
    numbers = [None] if ("observations", None) in keys else sorted(i for k, i in keys if k == "observations")
    if not numbers:
        names = sorted(n.removesuffix(".npy") for n in members)[:20]
        raise InputError(
            CODE,
            f"{where} holds neither 'observations'/'actions' nor 'observations_0'/'actions_0', ...; it holds {names}",
        )
    for i in numbers:
        if ("actions", i) not in keys:
            suffix = "" if i is None else f"_{i}"
            raise InputError(CODE, f"{where} has 'observations{suffix}' but no 'actions{suffix}'")
    return [(i, keys[("observations", i)], keys[("actions", i)]) for i in numbers]


def _pair(archive: zipfile.ZipFile, obs: zipfile.ZipInfo, act: zipfile.ZipInfo, where: str, i: int | None) -> Demo:
    name = f"{where}: {obs.filename.removesuffix('.npy')}"
    return Demo(_npy(archive, obs, where), _npy(archive, act, where), where=name if i is not None else where)


def episode_bounds(ends: np.ndarray, rows: int, where: str) -> list[tuple[int, int]]:
    """(start, end) of each episode: `episode_ends` must be integers, increasing, the last one the row count."""
    if ends.dtype.kind not in "iu" or ends.ndim != 1 or not len(ends):
        raise InputError(
            CODE,
            f"{where}: episode_ends must be a non-empty 1-D integer array (the exclusive end of each episode); it "
            f"has shape {ends.shape} of {ends.dtype}",
        )
    ends = ends.astype(np.int64)
    if np.any(np.diff(ends, prepend=0) <= 0) or ends[-1] != rows:
        more = " ..." if len(ends) > 10 else ""
        raise InputError(
            CODE,
            f"{where}: episode_ends {ends[:10].tolist()}{more} must increase and end at the {rows} rows of "
            "observations",
        )
    return list(zip([0, *ends[:-1].tolist()], ends.tolist(), strict=True))


def _episode_values(archive, members, name: str, episodes: int, where: str) -> np.ndarray:
    """A per-episode integer array (seeds, success_steps), -1 for each episode when the file has none."""
    member = members.get(f"{name}.npy")
    if member is None:
        return np.full(episodes, -1, np.int64)
    values = _npy(archive, member, where)
    if values.dtype.kind not in "iu" or values.shape != (episodes,):
        detail = f"{where}: {name} must be {episodes} integers, one per episode; it has shape {values.shape}"
        raise InputError(CODE, detail)
    return values


def _npy(archive: zipfile.ZipFile, member: zipfile.ZipInfo, where: str) -> np.ndarray:
    """One .npy member: its header checked against the member's size before anything is allocated."""
    name = f"{where}: {member.filename.removesuffix('.npy')}"
    with archive.open(member) as f:
        version = np.lib.format.read_magic(f)
        read_header = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
        if version not in read_header:
            raise InputError(CODE, f"{name}: unsupported .npy version {version}")
        shape, _, dtype = read_header[version](f, max_header_size=10_000)
        header_size = f.tell()
    if dtype.hasobject:
        detail = f"{name}: an object array (pickled objects are never loaded, allow_pickle=False)"
        raise InputError("pickle_refused", detail)
    if dtype.kind not in "fiu":
        raise InputError("bad_dtype", f"{name} must be a numeric array (float32), not {dtype}")
    claimed = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
    if claimed != member.file_size - header_size:
        raise InputError(
            CODE,
            f"{name}: the header claims shape {shape} of {dtype} ({claimed} bytes) but the member holds "
            f"{member.file_size - header_size} bytes",
        )
    with archive.open(member) as f:
        return np.lib.format.read_array(f, allow_pickle=False)
