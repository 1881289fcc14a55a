"""Demonstrations from a request: JSON, or an uploaded file (.npz read member by member without pickle, a
training-format .npz split at its `episode_ends`, robomimic-style .hdf5, a LeRobot episode .parquet); and POST
/adapt's two body forms, parsed into (robot, model, demos, settings).

Every failure is a ServerError with a 4xx status and a specific code; nothing here allocates more than the
body limit allows (an .npz header, an HDF5 dataset shape or a parquet file's metadata that claims more is refused
before it is read).
"""

from __future__ import annotations

import io
import re
import zipfile
import zlib
from typing import Any

import numpy as np
from fastapi import Request

from dmil_deploy.data.demos import Demo
from dmil_deploy.data.importers.common import natural_key
from dmil_deploy.deploy.adaptation import as_demo
from dmil_deploy.settings import InputError
from server.bodies import AdaptBody, DemoBody, adapt_settings, parse_multipart, parse_object, read_body, validated
from server.errors import ServerError, bad
from server.registry import Registry

NPZ_KEY = re.compile(r"(observations|actions)(?:_([0-9]{1,4}))?\.npy", re.ASCII)
EPISODE_ENDS = "episode_ends.npy"  # the training format (dmil_deploy/data/format.py): several demos in one pair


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
    """Demonstrations from an .npz: `observations`/`actions` (split at `episode_ends` when the file has them, as a
    training-format task file does), or `observations_<i>`/`actions_<i>` pairs."""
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
    ends_member = next((m for m in members if m.filename == EPISODE_ENDS), None)
    if ends_member is not None and pairs[0][0] is not None:
        raise bad("malformed_npz", "'episode_ends' splits 'observations'/'actions'; this .npz holds observations_<i>")
    demos = []
    for i, obs_member, act_member in pairs:
        suffix = "" if i is None else f"_{i}"
        if act_member is None:
            raise bad("malformed_npz", f"the .npz has 'observations{suffix}' but no 'actions{suffix}'")
        obs = _npy_member(archive, obs_member)
        act = _npy_member(archive, act_member)
        if ends_member is None:
            demos.append(_demo(obs, act, f"observations{suffix}"))
            continue
        if obs.ndim == 0 or act.ndim == 0 or len(obs) != len(act):
            raise bad("bad_shape", f"observations {obs.shape} and actions {act.shape} must have as many rows")
        bounds = _episode_bounds(_npy_member(archive, ends_member), len(obs))
        demos += [_demo(obs[s:e], act[s:e], f"episode {j} (rows {s}:{e})") for j, (s, e) in enumerate(bounds)]
    return demos


def _episode_bounds(ends: np.ndarray, rows: int) -> list[tuple[int, int]]:
    """(start, end) of each episode: `episode_ends` must be integers, increasing, the last one the row count."""
    if ends.dtype.kind not in "iu" or ends.ndim != 1 or not len(ends):
        raise bad(
            "malformed_npz",
            f"episode_ends must be a non-empty 1-D integer array (the exclusive end of each episode); it has shape "
            f"{ends.shape} of {ends.dtype}",
        )
    ends = ends.astype(np.int64)
    if np.any(np.diff(ends, prepend=0) <= 0) or ends[-1] != rows:
        raise bad(
            "malformed_npz",
            f"episode_ends {ends[:10].tolist()}{' ...' if len(ends) > 10 else ''} must increase and end at the "
            f"{rows} rows of observations",
        )
    return list(zip([0, *ends[:-1].tolist()], ends.tolist(), strict=True))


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
        raise ServerError(
            415, "unsupported_media_type", "this server has no h5py (pip install 'dmil-deploy[server]'): upload .npz"
        ) from err
    try:
        f = h5py.File(io.BytesIO(data), "r")
    except (OSError, ValueError) as err:
        raise bad("malformed_hdf5", f"the file is not a readable HDF5 file ({err})") from err
    with f:
        root = _hdf5_member(f, "data", h5py.Group, h5py)
        names = sorted(root.keys(), key=natural_key)  # demo_2 before demo_10, as robomimic numbers them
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
            wanted = [k["key"] for k in obs_keys]
            missing = [k for k in wanted if k not in obs_group]
            if missing:
                raise bad(
                    "malformed_hdf5",
                    f"data/{name}/obs has no {missing}: the model's obs_keys are {wanted}, the file's obs keys "
                    f"{sorted(obs_group.keys())[:50]}",
                )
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
                if parts[-1].shape[1] != k["dim"]:
                    raise bad(
                        "bad_size",
                        f"{where} holds {parts[-1].shape[1]} values per step; the model's obs_keys say {k['dim']}",
                    )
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


def demos_from_parquet(data: bytes, obs_keys: list[dict], max_unpacked: int) -> list[Demo]:
    """A LeRobot episode file: the model's obs_keys as columns, concatenated (else `observation.state`), and
    `action`; one demonstration per `episode_index` value, ordered by `frame_index` (dmil_deploy.data.importers)."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq

        from dmil_deploy.data.importers import lerobot
    except ImportError as err:
        raise ServerError(
            415,
            "unsupported_media_type",
            "this server has no pyarrow to read .parquet (pip install 'dmil-deploy[import]'): upload .npz or .hdf5",
        ) from err
    try:
        pf = pq.ParquetFile(pa.BufferReader(data))
        meta = pf.metadata
        names = pf.schema_arrow.names
    except (pa.ArrowException, ValueError, OSError) as err:
        raise bad("malformed_parquet", f"the file is not a readable .parquet file ({err})") from err
    # Every value a row group's column chunks claim, at 8 bytes each, before anything is decoded (a run-length
    # encoded column can decode to far more than the file's size).
    values = sum(
        meta.row_group(r).column(c).num_values for r in range(meta.num_row_groups) for c in range(meta.num_columns)
    )
    if (values + meta.num_rows) * 8 > max_unpacked:
        raise ServerError(
            413,
            "too_large",
            f"the .parquet claims {meta.num_rows} rows of {values} values, over the limit of {max_unpacked} bytes "
            "(--max-body-mb)",
        )
    wanted = [k["key"] for k in obs_keys]
    keys = wanted if all(k in names for k in wanted) else [lerobot.STATE]
    index = [c for c in lerobot.INDEX_COLUMNS if c in names]
    try:
        hint = f" (the model's obs_keys are {wanted}; a LeRobot episode has {lerobot.STATE!r} and {lerobot.ACTION!r})"
        lerobot.check_columns(names, [*keys, lerobot.ACTION], "the .parquet", hint)
        table = pf.read(columns=[*keys, lerobot.ACTION, *index])
        if table.nbytes > max_unpacked:
            raise ServerError(413, "too_large", f"the .parquet unpacks to {table.nbytes} bytes, over {max_unpacked}")
        if not table.num_rows:
            raise bad("empty", "the .parquet has no rows")
        columns, rows = lerobot.table_frames(table, [*keys, lerobot.ACTION], "the .parquet")
        grouped = lerobot.episodes(rows, table.num_rows, "the .parquet")
    except (pa.ArrowException, ValueError, OSError) as err:
        raise bad("malformed_parquet", str(err)) from err
    demos = []
    for episode, picked in grouped:
        obs = np.concatenate([columns[k][picked] for k in keys], axis=1)
        demos.append(_demo(obs, columns[lerobot.ACTION][picked], f"episode {episode}"))
    return demos


# ---------------------------------------------------------------------------------------------- POST /adapt


async def parse_adapt_request(request: Request, reg: Registry, limit: int, idle_timeout: float):
    """(robot_id, model or None, demos, AdaptSettings) from a JSON body or a multipart upload."""
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith(("application/json", "multipart/form-data")):
        raise ServerError(
            415,
            "unsupported_media_type",
            f"POST /adapt takes application/json or multipart/form-data, not {ctype or 'nothing'!r}",
        )
    body = await read_body(request, limit, idle_timeout)
    if ctype.startswith("application/json"):
        data = parse_object(body)
        if not isinstance(data.get("robot_id"), str):
            raise ServerError(422, "bad_request", "'robot_id' (a string) is required")
        parsed = validated(AdaptBody, data)
        return parsed.robot_id, parsed.model, demos_from_json(parsed.demonstrations), adapt_settings(parsed.settings)
    form = await parse_multipart(request, body, limit)
    robot_id, upload, model = form.get("robot_id"), form.get("file"), form.get("model")
    if not isinstance(robot_id, str):
        raise ServerError(422, "bad_request", "form field 'robot_id' is required")
    if model is not None and not isinstance(model, str):
        raise ServerError(422, "bad_request", "form field 'model' must be text")
    if upload is None or isinstance(upload, str):
        raise ServerError(422, "empty", "form field 'file' (an .npz, .hdf5 or .parquet upload) is required")
    settings_field = form.get("settings")
    if settings_field is not None and not isinstance(settings_field, str):
        raise ServerError(422, "bad_settings", "form field 'settings' must be JSON text")
    opts = adapt_settings(settings_field)
    data = await upload.read()
    filename = (upload.filename or "").lower()
    if filename.endswith((".hdf5", ".h5")):
        demos = demos_from_hdf5(data, reg.models[reg.model_for(robot_id, model)].spec["obs_keys"], limit)
    elif filename.endswith(".npz"):
        demos = demos_from_npz(data, limit)
    elif filename.endswith(".parquet"):
        demos = demos_from_parquet(data, reg.models[reg.model_for(robot_id, model)].spec["obs_keys"], limit)
    else:
        raise ServerError(
            415, "unsupported_media_type", f"upload an .npz, .hdf5 or .parquet file, not {filename!r:.80}"
        )
    return robot_id, model, demos, opts
