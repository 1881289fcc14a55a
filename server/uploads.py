"""Request bodies: their schemas (pydantic, also what the OpenAPI document shows), a bounded JSON parser, and
demonstrations from JSON or an uploaded file (.npz read member by member without pickle, robomimic-style .hdf5).

Every failure is a ServerError with a 4xx status and a specific code; nothing here allocates more than the
body limit allows (an .npz header or an HDF5 dataset shape that claims more is refused before it is read).
"""

from __future__ import annotations

import io
import json
import re
import zipfile
import zlib
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from dmil_deploy.data import Demo
from dmil_deploy.runtime import AdaptSettings, InputError, as_demo

from .models import ServerError

MAX_NUMBER_CHARS = 100  # a JSON number literal longer than this is refused (no robot sends one)
NPZ_KEY = re.compile(r"(observations|actions)(?:_([0-9]{1,4}))?\.npy", re.ASCII)


def bad(code: str, detail: str) -> ServerError:
    return ServerError(422, code, detail)


# ---------------------------------------------------------------------------------------------- body schemas


class Body(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class RegisterBody(Body):
    """PUT /robots/{id} (the body is optional when one model is loaded)."""

    model: str | None = None


class RollbackBody(Body):
    """POST /robots/{id}/rollback: the version to serve (0 = the base hierarchy)."""

    version: int


class SettingsBody(Body):
    """Adaptation settings, all optional (the bundle's defaults otherwise); bounds as in AdaptSettings."""

    steps: int | None = None
    lr: float | None = None
    seed: int | None = None
    levels: Literal["both", "high", "low"] | None = None
    clip_actions: bool = False


class DemoBody(Body):
    observations: list[list[float]]
    actions: list[list[float]]


class AdaptBody(Body):
    """POST /adapt as application/json."""

    robot_id: str
    model: str | None = None
    demonstrations: list[DemoBody] | None = None
    settings: SettingsBody | None = None


ADAPT_MULTIPART_SCHEMA = {
    "type": "object",
    "required": ["robot_id", "file"],
    "properties": {
        "robot_id": {"type": "string"},
        "model": {"type": "string"},
        "settings": {"type": "string", "description": "JSON object: SettingsBody"},
        "file": {"type": "string", "format": "binary", "description": ".npz or robomimic-style .hdf5/.h5"},
    },
}


def parse_json(body: bytes) -> Any:
    """json.loads with bounds: number literals of at most MAX_NUMBER_CHARS characters, nesting within Python's
    recursion limit. NaN and Infinity literals parse (as in Python), so demos holding them get `non_finite`."""

    def number(text: str, kind: type) -> Any:
        if len(text) > MAX_NUMBER_CHARS:
            raise ValueError(f"a number literal of {len(text)} characters (at most {MAX_NUMBER_CHARS})")
        return kind(text)

    try:
        return json.loads(body, parse_int=lambda t: number(t, int), parse_float=lambda t: number(t, float))
    except RecursionError:
        raise bad("bad_json", "the JSON is nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as err:  # JSONDecodeError is a ValueError
        raise bad("bad_json", f"the body is not valid JSON ({err})") from None


def validated(schema: type[BaseModel], data: Any, code: str = "bad_request") -> BaseModel:
    """`schema` validated from parsed JSON; the first error becomes a 422 {code, detail}."""
    try:
        return schema.model_validate(data)
    except ValidationError as err:
        first = err.errors(include_url=False, include_input=False)[0]
        where = ".".join(str(p) for p in first["loc"]) or "the body"
        loc0 = first["loc"][0] if first["loc"] else None
        code = {"settings": "bad_settings", "demonstrations": "bad_shape"}.get(loc0, code)
        more = f" ({err.error_count()} errors)" if err.error_count() > 1 else ""
        raise bad(code, f"{where}: {first['msg']}{more}") from None


def adapt_settings(raw: Any) -> AdaptSettings:
    """Adaptation settings from a JSON object (or, in a multipart form, its text), with the one validation."""
    if raw is None:
        return AdaptSettings()
    if isinstance(raw, str):
        raw = parse_json(raw.encode())
    if not isinstance(raw, dict | SettingsBody):
        raise bad("bad_settings", "settings must be an object with optional steps, lr, seed, levels, clip_actions")
    body = raw if isinstance(raw, SettingsBody) else validated(SettingsBody, raw, "bad_settings")
    try:
        return AdaptSettings(**body.model_dump()).check()
    except InputError as err:
        raise bad(err.code, err.detail) from err


# ---------------------------------------------------------------------------------------------- demonstrations


def demos_from_json(items: list[DemoBody] | None) -> list[Demo]:
    if items is None:
        raise bad("empty", "'demonstrations' is required (a list of {observations, actions})")
    if not items:
        raise bad("empty", "'demonstrations' must be a non-empty list of {observations, actions}")
    return [_demo(item.observations, item.actions, f"demonstration {i}") for i, item in enumerate(items)]


def _demo(obs: Any, act: Any, where: str) -> Demo:
    try:
        return as_demo(obs, act, where)
    except InputError as err:
        raise bad(err.code, err.detail) from err


def demos_from_npz(data: bytes, max_unpacked: int) -> list[Demo]:
    """Demonstrations from an .npz: `observations`/`actions`, or `observations_<i>`/`actions_<i>` pairs."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        members = archive.infolist()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, OSError) as err:
        raise bad("malformed_npz", f"the file is not a readable .npz (zip) archive ({err})") from err
    unpacked = sum(m.file_size for m in members)
    if unpacked > max_unpacked:
        raise ServerError(
            413, "too_large", f"the .npz unpacks to {unpacked} bytes, over the limit of {max_unpacked} (--max-body-mb)"
        )
    keys: dict[tuple[str, int | None], zipfile.ZipInfo] = {}
    for m in members:
        match = NPZ_KEY.fullmatch(m.filename)
        if match:
            keys[(match[1], None if match[2] is None else int(match[2]))] = m
    if ("observations", None) in keys:
        pairs = [(None, keys[("observations", None)], keys.get(("actions", None)))]
    else:
        idx = sorted(i for kind, i in keys if kind == "observations" and i is not None)
        pairs = [(i, keys[("observations", i)], keys.get(("actions", i))) for i in idx]
    if not pairs:
        names = sorted(m.filename.removesuffix(".npy") for m in members)[:20]
        raise bad(
            "malformed_npz",
            f"the .npz holds neither 'observations'/'actions' nor 'observations_0'/'actions_0', ...; it holds {names}",
        )
    demos = []
    for i, obs_member, act_member in pairs:
        suffix = "" if i is None else f"_{i}"
        if act_member is None:
            raise bad("malformed_npz", f"the .npz has 'observations{suffix}' but no 'actions{suffix}'")
        obs = _npy_member(archive, obs_member)
        act = _npy_member(archive, act_member)
        demos.append(_demo(obs, act, f"observations{suffix}"))
    return demos


def _npy_member(archive: zipfile.ZipFile, member: zipfile.ZipInfo) -> np.ndarray:
    """One .npy member: its header checked against the member's size before anything is allocated."""
    name = member.filename.removesuffix(".npy")
    try:
        with archive.open(member) as f:
            version = np.lib.format.read_magic(f)
            read_header = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
            if version not in read_header:
                raise ValueError(f"unsupported .npy version {version}")
            shape, _, dtype = read_header[version](f, max_header_size=10_000)
            header_size = f.tell()
        if dtype.hasobject:
            raise bad(
                "pickle_refused", f"{name}: an object array (pickled objects are never loaded, allow_pickle=False)"
            )
        if dtype.kind not in "fiu":
            raise bad("bad_dtype", f"{name} must be a numeric array (float32), not {dtype}")
        claimed = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
        if claimed != member.file_size - header_size:
            raise bad(
                "malformed_npz",
                f"{name}: the header claims shape {shape} of {dtype} ({claimed} bytes) but the member holds "
                f"{member.file_size - header_size} bytes",
            )
        with archive.open(member) as f:
            return np.lib.format.read_array(f, allow_pickle=False)
    except ServerError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, SyntaxError) as err:
        raise bad(
            "malformed_npz", f"{name} cannot be read: not an .npy array, or the archive is truncated ({err})"
        ) from err


def demos_from_hdf5(data: bytes, obs_keys: list[dict], max_unpacked: int) -> list[Demo]:
    """robomimic layout: data/<demo>/actions (T, act_dim) and data/<demo>/obs/<key> for each of the spec's keys."""
    try:
        import h5py
    except ImportError as err:
        raise ServerError(415, "unsupported", "this server has no h5py: upload .npz or JSON") from err
    try:
        f = h5py.File(io.BytesIO(data), "r")
    except (OSError, ValueError) as err:
        raise bad("malformed_hdf5", f"the file is not a readable HDF5 file ({err})") from err
    with f:
        root = _hdf5_member(f, "data", h5py.Group, h5py)
        names = sorted(root.keys())
        if not names:
            raise bad("malformed_hdf5", "the HDF5 file has no data/<demo> groups (robomimic layout)")
        budget = [max_unpacked]
        demos = []
        for name in names:
            g = _hdf5_member(root, name, h5py.Group, h5py, f"data/{name}")
            actions = _hdf5_array(g, "actions", f"data/{name}/actions", h5py, budget)
            if actions.ndim != 2:
                raise bad("malformed_hdf5", f"data/{name}/actions must be 2-D (T, act_dim), not shape {actions.shape}")
            obs_group = _hdf5_member(g, "obs", h5py.Group, h5py, f"data/{name}/obs")
            parts = []
            for k in obs_keys:
                where = f"data/{name}/obs/{k['key']}"
                part = _hdf5_array(obs_group, k["key"], where, h5py, budget)
                if part.ndim == 0 or len(part) != len(actions):
                    raise bad(
                        "malformed_hdf5",
                        f"{where} has shape {part.shape}: its first dimension must be the {len(actions)} steps of "
                        "the actions",
                    )
                parts.append(part.reshape(len(actions), -1))
            demos.append(_demo(np.concatenate(parts, axis=1), actions, f"data/{name}"))
    return demos


def _hdf5_member(group, key: str, kind: type, h5py, where: str | None = None):
    """group[key], refusing links to other files and members of the wrong kind."""
    where = where or key
    link = group.get(key, getlink=True)
    if link is None:
        raise bad("malformed_hdf5", f"the HDF5 file has no {where} (robomimic layout: data/<demo>/actions, obs/<key>)")
    if not isinstance(link, h5py.HardLink):
        raise bad("malformed_hdf5", f"{where} is a link to another file or object; only plain members are read")
    member = group[key]
    if not isinstance(member, kind):
        expected = "a group" if kind is h5py.Group else "a dataset"
        raise bad("malformed_hdf5", f"{where} must be {expected}")
    return member


def _hdf5_array(group, key: str, where: str, h5py, budget: list[int]) -> np.ndarray:
    """A numeric dataset read as float32, counted against the unpacked-size budget before it is read."""
    ds = _hdf5_member(group, key, h5py.Dataset, h5py, where)
    if ds.is_virtual or ds.external:
        raise bad("malformed_hdf5", f"{where} stores its data outside the file; only plain datasets are read")
    if ds.dtype.kind not in "fiu":
        raise bad("bad_dtype", f"{where} must be numeric (float32), not {ds.dtype}")
    size = int(np.prod(ds.shape, dtype=np.float64)) * 4
    budget[0] -= size
    if budget[0] < 0:
        raise ServerError(413, "too_large", "the HDF5 datasets unpack to more than the body limit (--max-body-mb)")
    try:
        return np.asarray(ds[()], dtype=np.float32)
    except (OSError, ValueError) as err:
        raise bad("malformed_hdf5", f"{where} cannot be read ({err})") from err
