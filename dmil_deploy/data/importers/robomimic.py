"""A robomimic HDF5 file, one task: `data/<demo>/obs/<key>` for the named keys (each flattened per step and
concatenated in the given order) as the observation, `data/<demo>/actions` as the action, demos in numeric order
(demo_2 before demo_10). `data.attrs["env_args"]` (JSON) gives the control rate (`env_kwargs.control_freq`);
`mask/<filter>` lists the demos of a filter (`--filter`). `states`, `rewards`, `dones` and other members are not
read. The file is read by dmil_deploy/data/readers/hdf5.py, the reader of POST /adapt's .hdf5 uploads too."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dmil_deploy.data.demos import Demo
from dmil_deploy.data.importers.actions import kinds_from_controller
from dmil_deploy.data.importers.common import ImportChoices, ImportedTask, check_episode, check_out, write_dataset
from dmil_deploy.data.readers.hdf5 import read_robomimic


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
    choices: ImportChoices | None = None,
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
    act_dim = read[0]["demos"][0].actions.shape[1] if read[0]["demos"] else 0
    named = kinds_from_controller(read[0]["env_args"], act_dim)
    return write_dataset(out, tasks, fewshot_per_task, manifest, obs_slots, embodiment, choices, named)


def read_file(path: Path, obs_keys: list[str], filter_key: str | None, control_rate_hz: float | None, progress):
    """One robomimic file's demos (each checked: at least 2 frames, finite), their names, its env_args, its
    control rate and the obs keys' sizes."""
    from tqdm import tqdm

    quiet = None if progress is None else not progress  # None: a bar only on a terminal
    bar = lambda names: tqdm(names, desc=f"{path.name} demos", unit="demo", disable=quiet)  # noqa: E731
    read = read_robomimic(
        path, obs_keys, str(path), filter_key=filter_key, named_by="--obs-keys", each=bar, env_args=True
    )
    rate = control_rate_hz or read.env_args.get("env_kwargs", {}).get("control_freq")
    if not isinstance(rate, int | float) or rate <= 0:
        raise ValueError(
            f"{path}: data.attrs['env_args'] gives no control rate (env_kwargs.control_freq): give the rate at "
            "which the demonstrations were recorded with --control-rate-hz"
        )
    for demo, name in zip(read.demos, read.names, strict=True):
        check_episode({**slot_columns(demo, read.dims), "actions": demo.actions}, f"{path}: data/{name}")
    return {"demos": read.demos, "names": read.names, "env_args": read.env_args, "rate": rate, "dims": read.dims}


def slot_columns(demo: Demo, dims: dict[str, int]) -> dict[str, np.ndarray]:
    """{obs/<key>: its columns of the observation}, so that a bad value is named by the key it came from."""
    ends = np.cumsum(list(dims.values()))
    return {f"obs/{k}": demo.observations[:, e - d : e] for (k, d), e in zip(dims.items(), ends, strict=True)}
