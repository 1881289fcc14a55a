"""Demonstrations from an HTTP request: JSON, or a multipart file (.npz without pickle, robomimic-style .hdf5)."""

from __future__ import annotations

import io
import json
import zipfile
from typing import Any

import numpy as np

from dmil_deploy.data import Demo

from .models import ServerError

MAX_SETTINGS_STEPS = 2000


def bad(code: str, detail: str) -> ServerError:
    return ServerError(422, code, detail)


def demos_from_json(items: Any) -> list[Demo]:
    if not isinstance(items, list) or not items:
        raise bad("empty", "'demonstrations' must be a non-empty list of {observations, actions}")
    demos = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or "observations" not in item or "actions" not in item:
            raise bad("bad_shape", f"demonstration {i} must be an object with 'observations' and 'actions'")
        demos.append(_demo(item["observations"], item["actions"], f"demonstration {i}"))
    return demos


def _demo(obs: Any, act: Any, where: str) -> Demo:
    try:
        o = np.asarray(obs, dtype=np.float32)
        a = np.asarray(act, dtype=np.float32)
    except (ValueError, TypeError) as err:
        raise bad("bad_shape", f"{where}: observations and actions must be rectangular number arrays ({err})") from err
    if o.ndim != 2 or a.ndim != 2:
        if o.size == 0 or a.size == 0:
            raise bad("empty", f"{where} has no steps")
        raise bad("bad_shape", f"{where}: observations and actions must be 2-D (T, dim); got {o.shape} and {a.shape}")
    if len(o) != len(a):
        raise bad("bad_shape", f"{where}: {len(o)} observations but {len(a)} actions")
    return Demo(o, a)


def demos_from_npz(data: bytes) -> list[Demo]:
    try:
        archive = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as err:
        raise bad("malformed_npz", f"the file is not a readable .npz archive ({err})") from err
    with archive:
        names = set(archive.files)
        if {"observations", "actions"} <= names:
            pairs = [("observations", "actions")]
        else:
            idx = sorted(int(n.split("_")[1]) for n in names if n.startswith("observations_") and n[13:].isdigit())
            pairs = [(f"observations_{i}", f"actions_{i}") for i in idx]
            if not pairs:
                raise bad(
                    "malformed_npz",
                    "the .npz holds neither 'observations'/'actions' nor "
                    f"'observations_0'/'actions_0', ...; it holds {sorted(names)}",
                )
        demos = []
        for o_name, a_name in pairs:
            if a_name not in names:
                raise bad("malformed_npz", f"the .npz has {o_name!r} but no {a_name!r}")
            try:
                obs, act = archive[o_name], archive[a_name]
            except ValueError as err:  # "Object arrays cannot be loaded when allow_pickle=False"
                raise bad("pickle_refused", f"{o_name}/{a_name}: {err} (pickled objects are never loaded)") from err
            except (OSError, zipfile.BadZipFile, EOFError) as err:
                raise bad(
                    "malformed_npz", f"{o_name}/{a_name} cannot be read: the archive is truncated ({err})"
                ) from err
            if obs.dtype.kind not in "fiu" or act.dtype.kind not in "fiu":
                raise bad(
                    "bad_dtype", f"{o_name}/{a_name} must be numeric arrays (float32), not {obs.dtype}/{act.dtype}"
                )
            demos.append(_demo(obs, act, o_name))
    return demos


def demos_from_hdf5(data: bytes, obs_keys: list[dict]) -> list[Demo]:
    try:
        import h5py
    except ImportError as err:
        raise ServerError(415, "unsupported", "this server has no h5py: upload .npz or JSON") from err
    try:
        f = h5py.File(io.BytesIO(data), "r")
    except OSError as err:
        raise bad("malformed_hdf5", f"the file is not a readable HDF5 file ({err})") from err
    with f:
        if "data" not in f or not len(f["data"]):
            raise bad("malformed_hdf5", "the HDF5 file has no data/<demo> groups (robomimic layout)")
        demos = []
        for name in sorted(f["data"].keys()):
            g = f["data"][name]
            missing = [k["key"] for k in obs_keys if f"obs/{k['key']}" not in g]
            if "actions" not in g or missing:
                raise bad(
                    "malformed_hdf5",
                    f"data/{name} lacks "
                    + ("actions" if "actions" not in g else f"obs keys {missing} (the spec's obs_keys)"),
                )
            obs = np.concatenate(
                [np.asarray(g[f"obs/{k['key']}"], np.float32).reshape(len(g["actions"]), -1) for k in obs_keys], axis=1
            )
            demos.append(_demo(obs, np.asarray(g["actions"], np.float32), f"data/{name}"))
    return demos


def parse_settings(raw: Any) -> dict[str, Any]:
    if raw is None:
        return {}
    if isinstance(raw, str):
        try:
            raw = json.loads(raw)
        except json.JSONDecodeError as err:
            raise bad("bad_settings", f"settings must be a JSON object ({err})") from err
    if not isinstance(raw, dict):
        raise bad("bad_settings", "settings must be an object with optional steps, lr, seed")
    unknown = set(raw) - {"steps", "lr", "seed"}
    if unknown:
        raise bad("bad_settings", f"unknown settings {sorted(unknown)}; allowed: steps, lr, seed")
    out: dict[str, Any] = {}
    if "steps" in raw:
        if not isinstance(raw["steps"], int) or not 0 <= raw["steps"] <= MAX_SETTINGS_STEPS:
            raise bad("bad_settings", f"steps must be an integer in [0, {MAX_SETTINGS_STEPS}]")
        out["steps"] = raw["steps"]
    if "lr" in raw:
        if not isinstance(raw["lr"], int | float) or not 0 < raw["lr"] <= 1:
            raise bad("bad_settings", "lr must be a number in (0, 1]")
        out["lr"] = float(raw["lr"])
    if "seed" in raw:
        if not isinstance(raw["seed"], int) or not 0 <= raw["seed"] < 2**31:
            raise bad("bad_settings", "seed must be an integer in [0, 2^31)")
        out["seed"] = raw["seed"]
    return out
