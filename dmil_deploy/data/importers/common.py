"""What the importers share: the output directory, task file names, the checks of an episode, and writing the
`dmil-demos/1` layout (train/<task>.npz, fewshot/<task>.npz, manifest.json) that `dmil train --data` reads."""

from __future__ import annotations

import contextlib
import json
import platform
import re
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np

from dmil_deploy.data.demos import Demo
from dmil_deploy.data.format import SPLITS, write_task_file
from dmil_deploy.data.importers.actions import resolve_channels
from dmil_deploy.files import atomic_write

SLUG_MAX = 80
TASK_FILE_NAMES = (
    "a task's file name is its name lower-cased, each run of characters other than a-z, 0-9, '.', '_' and '-' "
    f"replaced by one '-', stripped of '-' and '.' at both ends, at most {SLUG_MAX} characters ('task' if nothing is "
    "left); names that would clash get '-<n>' appended; tasks.<file name>.task holds the original name"
)


def task_file_names(names: list[str]) -> dict[str, str]:
    """{task name: a filesystem-safe, unique file name} (TASK_FILE_NAMES says how)."""
    out: dict[str, str] = {}
    used: set[str] = set()
    for name in names:
        slug = re.sub(r"[^a-z0-9._-]+", "-", name.lower()).strip("-.")[:SLUG_MAX].strip("-.") or "task"
        candidate, n = slug, 2
        while candidate in used:
            candidate, n = f"{slug}-{n}", n + 1
        used.add(candidate)
        out[name] = candidate
    return out


def check_episode(columns: dict[str, np.ndarray], where: str) -> None:
    """An episode's arrays ({name: (T, dim)}) must hold at least 2 frames and only finite values."""
    length = len(next(iter(columns.values())))
    if length < 2:
        raise ValueError(
            f"{where} has {length} frame{'s' if length != 1 else ''}; an episode needs at least 2 (a state and what "
            "follows it): remove it from the dataset"
        )
    for name, values in columns.items():
        bad = ~np.isfinite(values)
        if bad.any():
            frame, dim = (int(v) for v in np.argwhere(bad)[0])
            raise ValueError(
                f"{where}: {name} holds NaN or inf (in {int(bad.any(axis=1).sum())} frame(s); the first at frame "
                f"{frame}, value {dim}): clean or remove the episode"
            )


def check_out(out: str | Path, force: bool) -> Path:
    """OUT must be missing or empty, unless `force` (then write_dataset replaces the layout's files there)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a directory")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise ValueError(f"--out {out} is not empty: choose a new directory, or give --force to replace its data")
    return out


@dataclass
class ImportedTask:
    """One task's episodes, as read; `info`: what the manifest records of it beside the counts."""

    name: str
    demos: list[Demo]
    info: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ImportChoices:
    """What the user says of a dataset beyond its files (`dmil import` options)."""

    action_kinds: list[str] | None = None  # one for all channels, or one per channel (actions.py)
    action_readings: list[int] | None = None  # per absolute channel: the observation dimension reading its joint
    heldout: list[str] | None = None  # tasks kept out of training: every episode in fewshot/, the test split


def write_dataset(
    out: Path,
    tasks: list[ImportedTask],
    fewshot_per_task: int,
    manifest: dict,
    obs_keys: list[tuple[str, int]],
    embodiment: str | None,
    choices: ImportChoices | None,
    named: tuple[list, list] | None = None,
) -> dict:
    """Write every task (its last `fewshot_per_task` episodes to fewshot/; every episode of a `heldout` task there,
    in the test split, none in train) and manifest.json; returns the manifest. `manifest` holds what the importer
    knows (source, suite, control_rate_hz), `named` what the dataset's channel names say of the action kinds
    (actions.kinds_from_names); the rest is computed here."""
    if not tasks:
        raise ValueError("nothing to import: the dataset holds no episodes")
    if fewshot_per_task < 0:
        raise ValueError(f"--fewshot-per-task must be 0 or more, not {fewshot_per_task}")
    names = task_file_names([t.name for t in tasks])
    choices = choices or ImportChoices()
    held = heldout_tasks(choices.heldout or [], names)
    if len(held) == len(tasks):
        raise ValueError("--heldout names every task: leave at least one to train on")
    short = {t.name: len(t.demos) for t in tasks if len(t.demos) <= fewshot_per_task and t.name not in held}
    if short:
        raise ValueError(
            f"--fewshot-per-task {fewshot_per_task} would leave no episode to train on for tasks {short} "
            "(their episode counts): ask for fewer"
        )
    all_demos = [d for t in tasks for d in t.demos]
    dims = {(d.observations.shape[1], d.actions.shape[1]) for d in all_demos}
    if len(dims) != 1:
        raise ValueError(f"the episodes disagree on (obs_dim, act_dim): {sorted(dims)}")
    (obs_dim, act_dim) = dims.pop()
    channels = resolve_channels(act_dim, embodiment, choices.action_kinds, choices.action_readings, named)
    if any(r is not None and r >= obs_dim for r in channels.readings):
        raise ValueError(f"--action-readings {channels.readings}: the observation has {obs_dim} dimensions")
    actions = np.concatenate([d.actions for d in all_demos])
    for split in SPLITS:  # what an earlier import left (check_out let it through only with --force)
        for stale in (out / split).glob("*.npz"):
            stale.unlink()
    per_task = {}
    for t in tasks:
        cut = 0 if t.name in held else len(t.demos) - fewshot_per_task
        train, fewshot = t.demos[:cut], t.demos[cut:]
        if train:
            write_task_file(out / "train" / f"{names[t.name]}.npz", train)
        if fewshot:
            write_task_file(out / "fewshot" / f"{names[t.name]}.npz", fewshot)
        per_task[names[t.name]] = {
            "task": t.name,
            **t.info,
            "episodes": len(train),
            "steps": int(sum(len(d) for d in train)),
            "fewshot_episodes": len(fewshot),
            "fewshot_steps": int(sum(len(d) for d in fewshot)),
        }
    full = {
        "format": "dmil-demos/1",
        "env": "custom",
        **manifest,
        "embodiment": embodiment,
        "obs_dim": int(obs_dim),
        "act_dim": int(act_dim),
        "obs_keys": [{"key": key, "dim": int(dim)} for key, dim in obs_keys],
        **channels.manifest(actions),
        "split": {
            "train": sorted(f for f, t in per_task.items() if t["task"] not in held),
            "test": sorted(names[t] for t in held),
        },
        "fewshot_per_task": fewshot_per_task,
        "task_file_names": TASK_FILE_NAMES,
        "tasks": per_task,
        "versions": _versions(),
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "manifest.json", lambda tmp: tmp.write_text(json.dumps(full, indent=1) + "\n"))
    return full


def heldout_tasks(heldout: list[str], file_names: dict[str, str]) -> set[str]:
    """The tasks `--heldout` names (by task name or by file name)."""
    by_file = {file: task for task, file in file_names.items()}
    unknown = [h for h in heldout if h not in file_names and h not in by_file]
    if unknown:
        raise ValueError(f"--heldout: no task {unknown} in the dataset; its tasks are {sorted(file_names)[:20]}")
    return {h if h in file_names else by_file[h] for h in heldout}


def recorded_embodiment(value: str | None) -> str | None:
    """What `--embodiment` records: a key as given, an existing file as its absolute path (`dmil train` reads a
    relative path against the data directory)."""
    if value and Path(value).is_file():
        return str(Path(value).resolve())
    return value


def _versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("dmil-deploy", "numpy", "pyarrow", "h5py"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[pkg] = metadata.version(pkg)
    return out
