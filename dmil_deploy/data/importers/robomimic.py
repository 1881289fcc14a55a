"""A robomimic HDF5 file, one task: `data/<demo>/obs/<key>` for the named keys (each flattened per step and
concatenated in the given order) as the observation, `data/<demo>/actions` as the action, demos in numeric order
(demo_2 before demo_10). `data.attrs["env_args"]` (JSON) gives the control rate (`env_kwargs.control_freq`);
`mask/<filter>` lists the demos of a filter (`--filter`). `states`, `rewards`, `dones` and other members are not
read."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dmil_deploy.data.demos import Demo
from dmil_deploy.data.importers.common import ImportedTask, check_episode, check_out, natural_key, write_dataset


def read_env_args(data, path: Path) -> dict:
    raw = data.attrs.get("env_args")
    if raw is None:
        return {}
    try:
        env_args = json.loads(raw.decode() if isinstance(raw, bytes) else str(raw))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: data.attrs['env_args'] is not JSON ({err})") from err
    return env_args if isinstance(env_args, dict) else {}


def demo_names(f, path: Path, filter_key: str | None) -> list[str]:
    """The demos to read, in numeric order: every data/<demo> group, or those of mask/<filter_key>."""
    import h5py

    names = sorted((n for n in f["data"] if isinstance(f["data"][n], h5py.Group)), key=natural_key)
    if filter_key is None:
        return names
    masks = sorted(f["mask"]) if "mask" in f else []
    if filter_key not in masks:
        raise ValueError(f"{path}: no mask/{filter_key}; the file's filters are {masks}")
    wanted = {n.decode() if isinstance(n, bytes) else str(n) for n in f["mask"][filter_key][()]}
    unknown = sorted(wanted - set(names), key=natural_key)
    if unknown:
        raise ValueError(f"{path}: mask/{filter_key} names demos that data/ does not hold: {unknown[:10]}")
    return [n for n in names if n in wanted]


def import_robomimic(
    files: str | Path | list[str | Path],
    out: str | Path,
    obs_keys: list[str],
    task: str | None = None,
    control_rate_hz: float | None = None,
    filter_key: str | None = None,
    fewshot_per_task: int = 0,
    embodiment: str | None = None,
    force: bool = False,
    progress: bool | None = None,
) -> dict:
    """Import robomimic files, one task each (named `task` when there is one file, else each file's stem), into
    `out` (the dmil-demos/1 layout); returns the manifest."""
    paths = [Path(f) for f in ([files] if isinstance(files, str | Path) else files)]
    if not obs_keys:
        raise ValueError("give the observation keys with --obs-keys (e.g. robot0_eef_pos robot0_eef_quat object)")
    if task and len(paths) > 1:
        raise ValueError("--task names the task of one file; with several, each file's stem names its task")
    stems = [p.stem for p in paths]
    if len(set(stems)) != len(stems):
        raise ValueError(f"two files have the same name {sorted(s for s in stems if stems.count(s) > 1)}: rename one")
    for path in paths:
        if not path.is_file():
            raise ValueError(f"{path}: no such file")
    out = check_out(out, force)
    read = [read_file(p, obs_keys, filter_key, control_rate_hz, progress) for p in paths]
    rates = {r["rate"] for r in read}
    if len(rates) != 1:
        raise ValueError(f"the files were recorded at different control rates {sorted(rates)}: import them apart")
    layouts = {tuple(r["dims"].items()) for r in read}
    if len(layouts) != 1:
        raise ValueError(f"the files' observation keys have different sizes: {sorted(layouts)}")
    tasks = [
        ImportedTask(task or path.stem, r["demos"], {"source_file": str(path.resolve()), "source_demos": r["names"]})
        for path, r in zip(paths, read, strict=True)
    ]
    manifest = {
        "source": {
            "kind": "robomimic",
            "path": [str(p.resolve()) for p in paths] if len(paths) > 1 else str(paths[0].resolve()),
            "env_name": read[0]["env_args"].get("env_name"),
            "env_version": read[0]["env_args"].get("env_version"),
            "filter": filter_key,
        },
        "suite": paths[0].stem if len(paths) == 1 else paths[0].parent.name or "robomimic",
        "control_rate_hz": float(rates.pop()),
    }
    obs_slots = [(k, read[0]["dims"][k]) for k in obs_keys]
    return write_dataset(out, tasks, fewshot_per_task, manifest, obs_slots, embodiment)


def read_file(path: Path, obs_keys: list[str], filter_key: str | None, control_rate_hz: float | None, progress):
    """One robomimic file's demos, their names, its env_args, its control rate and the obs keys' sizes."""
    import h5py
    from tqdm import tqdm

    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise ValueError(f"{path}: not a readable HDF5 file ({err})") from err
    with f:
        if not isinstance(f.get("data"), h5py.Group):
            raise ValueError(f"{path}: no 'data' group, so not a robomimic file (data/<demo>/obs/<key>, actions)")
        env_args = read_env_args(f["data"], path)
        names = demo_names(f, path, filter_key)
        if not names:
            raise ValueError(f"{path}: data/ holds no demo groups")
        rate = control_rate_hz or env_args.get("env_kwargs", {}).get("control_freq")
        if not isinstance(rate, int | float) or rate <= 0:
            raise ValueError(
                f"{path}: data.attrs['env_args'] gives no control rate (env_kwargs.control_freq): give the rate at "
                "which the demonstrations were recorded with --control-rate-hz"
            )
        dims: dict[str, int] = {}
        demos = []
        quiet = None if progress is None else not progress  # None: a bar only on a terminal
        for name in tqdm(names, desc=f"{path.name} demos", unit="demo", disable=quiet):
            demos.append(read_demo(f["data"][name], f"{path}: data/{name}", obs_keys, dims, h5py))
    return {"demos": demos, "names": names, "env_args": env_args, "rate": rate, "dims": dims}


def read_demo(g, where: str, obs_keys: list[str], dims: dict[str, int], h5py) -> Demo:
    """One demo group: the obs keys concatenated in order, and its actions (`dims`: the sizes every demo shares)."""
    if "actions" not in g:
        raise ValueError(f"{where} has no actions; its members are {sorted(g)}")
    actions = np.asarray(g["actions"][()], dtype=np.float32)
    if actions.ndim != 2:
        raise ValueError(f"{where}/actions has shape {actions.shape}; it must be (steps, act_dim)")
    if not isinstance(g.get("obs"), h5py.Group):
        raise ValueError(
            f"{where} has no obs group (its members are {sorted(g)}); a file of simulator states only needs "
            "robomimic's dataset_states_to_obs.py first"
        )
    missing = [k for k in obs_keys if k not in g["obs"]]
    if missing:
        raise ValueError(f"{where}/obs has no {missing}; its obs keys are {sorted(g['obs'])}")
    parts = {}
    for key in obs_keys:
        part = np.asarray(g["obs"][key][()], dtype=np.float32)
        if part.ndim == 0 or len(part) != len(actions):
            raise ValueError(
                f"{where}/obs/{key} has shape {part.shape}: its first dimension must be the {len(actions)} "
                "steps of the actions"
            )
        parts[key] = part.reshape(len(actions), -1)
        if dims.setdefault(key, parts[key].shape[1]) != parts[key].shape[1]:
            raise ValueError(
                f"{where}/obs/{key} holds {parts[key].shape[1]} values per step, the first demo's "
                f"{dims[key]}: every demo must have the same obs layout"
            )
    check_episode({**{f"obs/{k}": v for k, v in parts.items()}, "actions": actions}, where)
    return Demo(np.concatenate(list(parts.values()), axis=1), actions, where=where)
