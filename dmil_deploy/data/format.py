"""The on-disk demonstration format: one `.npz` per task, readable with numpy alone.

    <root>/manifest.json                  what was collected, how, and with which package versions
    <root>/<split>/<task>.npz             split: "train" (meta-training demos) or "fewshot" (adaptation demos)
        observations   float32 (N, obs_dim)   every episode's states, concatenated
        actions        float32 (N, act_dim)   the actions to imitate (the clean expert actions)
        episode_ends   int64   (E,)           exclusive end index of each episode in the arrays above
        seeds          int64   (E,)           the seed each episode was drawn from
        success_steps  int64   (E,)           first step at which the task succeeded (-1: not recorded)

A user's own robot data in this layout (any obs_dim / act_dim; seeds and success_steps may be omitted) trains
with `dmil train --data <root>`. Files are read by dmil_deploy/data/readers/npz.py, never with pickle.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dmil_deploy.data.demos import Demo
from dmil_deploy.data.readers.npz import read_npz
from dmil_deploy.files import atomic_write

SPLITS = ("train", "fewshot")


def write_task_file(path: str | Path, demos: list[Demo]) -> None:
    """Write atomically (temp file, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {
        "observations": np.concatenate([d.observations for d in demos]).astype(np.float32),
        "actions": np.concatenate([d.actions for d in demos]).astype(np.float32),
        "episode_ends": np.cumsum([len(d) for d in demos]).astype(np.int64),
        "seeds": np.array([d.info.get("seed", -1) for d in demos], dtype=np.int64),
        "success_steps": np.array([d.info.get("success_step", -1) for d in demos], dtype=np.int64),
    }
    atomic_write(path, lambda tmp: np.savez(tmp, **arrays), suffix=".tmp.npz")


def read_task_file(path: str | Path) -> list[Demo]:
    """A task file's episodes, by the one .npz reader (headers checked against sizes, no pickle): InputError, a
    ValueError, naming the file."""
    path = Path(path)
    demos = read_npz(path, str(path), training=True)
    for demo in demos:
        demo.info["task"] = path.stem
    return demos


def load_split(root: str | Path, split: str = "train", tasks: list[str] | None = None) -> dict[str, list[Demo]]:
    """{task: demos} for every task file of a split (or the named tasks)."""
    directory = Path(root) / split
    if not directory.is_dir():
        raise FileNotFoundError(f"no {split!r} demonstrations under {root} (expected {directory}/<task>.npz)")
    files = sorted(directory.glob("*.npz"))
    if tasks is not None:
        wanted = {t: directory / f"{t}.npz" for t in tasks}
        missing = [t for t, p in wanted.items() if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"{directory}: no demonstrations for {missing}")
        files = list(wanted.values())
    if not files:
        raise FileNotFoundError(f"{directory} holds no <task>.npz files")
    return {p.stem: read_task_file(p) for p in files}


def read_fewshot(root: str | Path, task: str, at_least: int = 1, why: str = "") -> list[Demo]:
    """A task's few-shot demonstrations (what evaluation adapts on and measures with), at least `at_least` of them
    (`why`: what needs them, for the message)."""
    path = Path(root) / "fewshot" / f"{task}.npz"
    if not path.is_file():
        raise FileNotFoundError(
            f"no few-shot demonstrations of {task!r} ({path}): evaluation adapts on demonstrations kept out of "
            "training, in <data>/fewshot/<task>.npz (`dmil collect` writes them; `dmil import ... --fewshot-per-task "
            "N` keeps N episodes of each task there)"
        )
    demos = read_task_file(path)
    if len(demos) < at_least:
        raise ValueError(f"{path} holds {len(demos)} demonstration(s); {why or 'this'} needs at least {at_least}")
    return demos


def read_manifest(root: str | Path) -> dict:
    path = Path(root) / "manifest.json"
    return json.loads(path.read_text()) if path.is_file() else {}
