"""The robomimic `.hdf5` reader: `data/<demo>/obs/<key>` for the named keys (each flattened per step, concatenated
in the given order) as the observation, `data/<demo>/actions` as the action, demos in numeric order (demo_2 before
demo_10) or those of `mask/<filter>`; `data.attrs["env_args"]` (JSON) as written. Only plain members are read:
links (soft or to another file), virtual and external datasets are refused, so is a member under data/ that is
not a group. Each dataset is read as float32 directly (never at its stored width first), counted against the
budget before it is read; an uncompressed one may claim no more bytes than the file holds."""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dmil_deploy.data.demos import Demo
from dmil_deploy.data.readers.common import Budget, failures_as, natural_key
from dmil_deploy.settings import InputError

CODE = "malformed_hdf5"
LAYOUT = "robomimic layout: data/<demo>/actions, data/<demo>/obs/<key>"


@dataclass
class RobomimicFile:
    demos: list[Demo]
    names: list[str]  # data/<name> of each demo, in order
    env_args: dict  # data.attrs["env_args"] when asked for, else (or without it) {}
    dims: dict[str, int]  # each obs key's values per step


@dataclass
class _Context:
    h5py: object
    where: str
    budget: Budget
    file_size: int
    given: set[str]  # the obs keys whose size the caller gave
    named_by: str  # who asked for the obs keys, in a message


def read_robomimic(
    source: bytes | Path,
    obs_keys: list[str],
    where: str,
    budget: int | None = None,
    filter_key: str | None = None,
    dims: dict[str, int] | None = None,
    named_by: str = "the obs keys asked for",
    each: Callable[[list[str]], Iterable[str]] = iter,
    env_args: bool = False,
) -> RobomimicFile:
    """The demos of a robomimic file (bytes or a path). `dims`: each key's values per step that the caller needs
    (checked key by key: bad_size); else every demo must share the first one's. `named_by`: who asked for the keys
    (`--obs-keys`, `the model's obs_keys`), for the messages; `each` wraps the demo names read (a progress bar);
    `env_args`: read data.attrs["env_args"] too (attributes are read only when asked for: a corrupt attribute
    message can loop libhdf5 forever). Raises InputError naming `where`."""
    try:
        import h5py
    except ImportError as err:
        detail = "no h5py here to read .hdf5 (pip install 'dmil-deploy[server]')"
        raise InputError("unsupported_media_type", detail) from err
    with failures_as(CODE, where):
        f = h5py.File(io.BytesIO(source) if isinstance(source, bytes) else source, "r")
        with f:
            size = len(source) if isinstance(source, bytes) else Path(source).stat().st_size
            cx = _Context(h5py, where, Budget(budget, where), size, set(dims or {}), named_by)
            data = _member(cx, f, "data", h5py.Group)
            names = _demo_names(cx, f, data, filter_key)
            wanted = dict(dims or {})
            demos = [_demo(cx, data, name, obs_keys, wanted) for name in each(names)]
            return RobomimicFile(demos, names, _env_args(cx, data) if env_args else {}, wanted)


def _demo_names(cx: _Context, f, data, filter_key: str | None) -> list[str]:
    """Every data/<demo> group in numeric order, or those of mask/<filter_key>."""
    names = sorted(data.keys(), key=natural_key)
    for name in names:
        _member(cx, data, name, cx.h5py.Group, f"data/{name}")
    if not names:
        raise InputError(CODE, f"{cx.where}: data/ holds no demo groups ({LAYOUT})")
    if filter_key is None:
        return names
    group = _member(cx, f, "mask", cx.h5py.Group) if "mask" in f else None
    masks = sorted(group) if group is not None else []
    if filter_key not in masks:
        raise InputError(CODE, f"{cx.where}: no mask/{filter_key}; the file's filters are {masks}")
    listed = _member(cx, group, filter_key, cx.h5py.Dataset, f"mask/{filter_key}")[()]
    wanted = {n.decode() if isinstance(n, bytes) else str(n) for n in np.atleast_1d(listed)}
    unknown = sorted(wanted - set(names), key=natural_key)
    if unknown:
        raise InputError(CODE, f"{cx.where}: mask/{filter_key} names demos that data/ does not hold: {unknown[:10]}")
    return [n for n in names if n in wanted]


def _env_args(cx: _Context, data) -> dict:
    raw = data.attrs.get("env_args")
    if raw is None:
        return {}
    try:
        env_args = json.loads(raw.decode() if isinstance(raw, bytes) else str(raw))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(CODE, f"{cx.where}: data.attrs['env_args'] is not JSON ({err})") from err
    return env_args if isinstance(env_args, dict) else {}


def _demo(cx: _Context, data, name: str, obs_keys: list[str], dims: dict[str, int]) -> Demo:
    """One demo group: the obs keys concatenated in order, and its actions; `dims` the sizes every demo shares."""
    at, g = f"data/{name}", data[name]
    if "actions" not in g:
        raise InputError(CODE, f"{cx.where}: {at} has no actions; its members are {sorted(g)[:50]}")
    actions = _array(cx, g, "actions", f"{at}/actions")
    if actions.ndim != 2:
        raise InputError(CODE, f"{cx.where}: {at}/actions has shape {actions.shape}; it must be (steps, act_dim)")
    if "obs" not in g:
        raise InputError(
            CODE,
            f"{cx.where}: {at} has no obs group (its members are {sorted(g)[:50]}); a file of simulator states only "
            "needs robomimic's dataset_states_to_obs.py first",
        )
    obs = _member(cx, g, "obs", cx.h5py.Group, f"{at}/obs")
    missing = [k for k in obs_keys if k not in obs]
    if missing:
        have, asked = sorted(obs)[:50], f"{cx.named_by}: {obs_keys}"
        raise InputError(CODE, f"{cx.where}: {at}/obs has no {missing}; its obs keys are {have} ({asked})")
    parts = [_slot(cx, obs, key, f"{at}/obs/{key}", len(actions), dims) for key in obs_keys]
    if len(parts) > 1:  # the observation is a copy of its slots: counted too
        cx.budget.take(sum(p.nbytes for p in parts), f"{at}/obs")
    observations = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)
    return Demo(observations, actions, where=f"{cx.where}: {at}")


def _slot(cx: _Context, obs, key: str, at: str, steps: int, dims: dict[str, int]) -> np.ndarray:
    part = _array(cx, obs, key, at)
    if part.ndim == 0 or len(part) != steps:
        raise InputError(
            CODE,
            f"{cx.where}: {at} has shape {part.shape}: its first dimension must be the {steps} steps of the actions",
        )
    part = part.reshape(steps, -1)
    expected = dims.setdefault(key, part.shape[1])
    if part.shape[1] != expected:
        source = f"{cx.named_by} say" if key in cx.given else "the first demo's, and every demo must match:"
        raise InputError("bad_size", f"{cx.where}: {at} holds {part.shape[1]} values per step; {source} {expected}")
    return part


def _member(cx: _Context, group, key: str, kind: type, at: str | None = None):
    """group[key], refusing links (soft, or to another file) and members of the wrong kind."""
    at = at or key
    link = group.get(key, getlink=True)
    if link is None:
        raise InputError(CODE, f"{cx.where}: no {at} ({LAYOUT})")
    if not isinstance(link, cx.h5py.HardLink):
        raise InputError(CODE, f"{cx.where}: {at} is a link to another file or object; only plain members are read")
    member = group[key]
    if not isinstance(member, kind):
        raise InputError(CODE, f"{cx.where}: {at} must be {'a group' if kind is cx.h5py.Group else 'a dataset'}")
    return member


def _array(cx: _Context, group, key: str, at: str) -> np.ndarray:
    """A numeric dataset read as float32, counted against the budget at 4 bytes a value before it is read."""
    ds = _member(cx, group, key, cx.h5py.Dataset, at)
    if ds.is_virtual or ds.external:
        raise InputError(CODE, f"{cx.where}: {at} stores its data outside the file; only plain datasets are read")
    if ds.dtype.kind not in "fiu":
        raise InputError("bad_dtype", f"{cx.where}: {at} must be numeric (float32), not {ds.dtype}")
    if ds.chunks is None and ds.nbytes > cx.file_size:
        detail = f"{cx.where}: {at} claims shape {ds.shape} ({ds.nbytes} bytes), more than the file holds"
        raise InputError(CODE, detail)
    cx.budget.take(float(np.prod(ds.shape, dtype=np.float64)) * 4, at)
    with np.errstate(over="ignore"):  # a float64 beyond float32 reads as inf, which the demo checks refuse
        return ds.astype(np.float32)[()]
