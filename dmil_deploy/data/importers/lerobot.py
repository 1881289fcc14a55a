"""A LeRobotDataset directory (codebase v2.0, v2.1 or v3.0), read from disk with pyarrow alone (no hub, no lerobot
package, no video): every parquet file under data/, rows grouped by `episode_index` and ordered by `frame_index`.

    meta/info.json            codebase_version, fps (-> control_rate_hz), robot_type
    meta/tasks.jsonl          v2.x: one {"task_index", "task"} per line
    meta/tasks.parquet        v3.0: a `task_index` column, the task string as the (pandas) index or a `task` column
    data/chunk-XXX/*.parquet  v2.x: episode_XXXXXX.parquet, one episode each; v3.0: file-XXX.parquet, several

The state of a frame is the `observation.state` column (or the named columns concatenated in order, each a
fixed-length number vector per frame), its action the `action` column; an episode's task is its rows' `task_index`
through the tasks table. Each file is read by dmil_deploy/data/readers/parquet.py, the reader of POST /adapt's
`.parquet` uploads too.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dmil_deploy.data.demos import Demo
from dmil_deploy.data.importers.actions import kinds_from_names
from dmil_deploy.data.importers.common import ImportChoices, ImportedTask, check_episode, check_out, write_dataset
from dmil_deploy.data.readers.parquet import ACTION, INDEX_COLUMNS, STATE, check_columns, episodes, read_frames

VERSIONS = ("v2.0", "v2.1", "v3.0")
LAYOUT = "meta/info.json, meta/tasks.jsonl (v2.x) or meta/tasks.parquet (v3.0), data/chunk-XXX/*.parquet"


# ---------------------------------------------------------------------------------------------- a dataset directory


def read_info(root: Path) -> dict:
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise ValueError(
            f"{root}: no meta/info.json, so not a LeRobotDataset directory (expected {LAYOUT}); give the dataset's "
            "root, the directory that holds meta/ and data/"
        )
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not JSON ({err})") from err
    version = info.get("codebase_version") if isinstance(info, dict) else None
    if version not in VERSIONS:
        raise ValueError(
            f"{path}: codebase_version {version!r}; this importer reads {', '.join(VERSIONS)} (convert an older "
            "dataset with lerobot's conversion script first)"
        )
    return info


def read_tasks(root: Path, version: str) -> tuple[dict[int, str], Path]:
    """{task_index: task string} and the file it came from."""
    if version.startswith("v2"):
        path = root / "meta" / "tasks.jsonl"
        if not path.is_file():
            raise ValueError(f"{root}: no meta/tasks.jsonl (a {version} dataset lists its tasks there)")
        tasks = {}
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                item = json.loads(line)
                tasks[int(item["task_index"])] = str(item["task"])
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
                raise ValueError(f'{path}, line {n}: not a {{"task_index", "task"}} object ({err})') from err
        return tasks, path
    path = root / "meta" / "tasks.parquet"
    if not path.is_file():
        raise ValueError(f"{root}: no meta/tasks.parquet (a {version} dataset lists its tasks there)")
    table = pq.read_table(path)
    check_columns(table.column_names, ["task_index"], str(path))
    pandas = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}"))
    candidates = ["task"] + [c for c in pandas.get("index_columns", []) if isinstance(c, str)]
    candidates += [f.name for f in table.schema if pa.types.is_string(f.type) or pa.types.is_large_string(f.type)]
    text = next((c for c in candidates if c in table.column_names and c != "task_index"), None)
    if text is None:
        raise ValueError(f"{path}: no column of task strings beside task_index; its columns are {table.column_names}")
    return dict(zip(table.column("task_index").to_pylist(), table.column(text).to_pylist(), strict=True)), path


def import_lerobot(
    root: str | Path,
    out: str | Path,
    state_keys: list[str] | None = None,
    action_key: str = ACTION,
    fewshot_per_task: int = 0,
    control_rate_hz: float | None = None,
    embodiment: str | None = None,
    force: bool = False,
    progress: bool | None = None,
    choices: ImportChoices | None = None,
) -> dict:
    """Import a LeRobotDataset directory into `out` (the dmil-demos/1 layout); returns the manifest."""
    from tqdm import tqdm

    quiet = None if progress is None else not progress  # None: a bar only on a terminal
    root = Path(root)
    info = read_info(root)
    version = info["codebase_version"]
    out = check_out(out, force)
    tasks, tasks_file = read_tasks(root, version)
    files = sorted((root / "data").rglob("*.parquet"))
    if not files:
        raise ValueError(f"{root}/data: no .parquet files (expected data/chunk-XXX/*.parquet)")
    keys = list(state_keys or [STATE])
    hint = "; name the state columns with --state-keys and the action column with --action-key"
    values: dict[str, list[np.ndarray]] = {k: [] for k in [*keys, action_key]}
    index: dict[str, list[np.ndarray]] = {k: [] for k in INDEX_COLUMNS}
    source: list[np.ndarray] = []
    for n, path in enumerate(tqdm(files, desc="reading", unit="file", disable=quiet)):
        frames = read_frames(path, [*keys, action_key], str(path), index=INDEX_COLUMNS, hint=hint)
        if not frames.rows:
            continue
        for k, v in frames.values.items():
            if values[k] and values[k][0].shape[1] != v.shape[1]:
                raise ValueError(
                    f"{path}: column {k!r} holds {v.shape[1]} values per frame where {files[source[0][0]]} holds "
                    f"{values[k][0].shape[1]}; every frame's vector must have the same length"
                )
            values[k].append(v)
        for k, v in frames.index.items():
            index[k].append(v)
        source.append(np.full(frames.rows, n, np.int32))
    if not source:
        raise ValueError(f"{root}/data: its {len(files)} .parquet files hold no rows")
    columns = {k: np.concatenate(v) for k, v in values.items()}
    indices = {k: np.concatenate(v) for k, v in index.items()}
    rows = np.concatenate(source)
    by_task: dict[int, ImportedTask] = {}
    grouped = episodes(indices, len(rows), str(root / "data"))
    for episode, picked in tqdm(grouped, desc="episodes", unit="episode", disable=quiet):
        where = f"{files[rows[picked[0]]]}: episode {episode}"
        task_ids = np.unique(indices["task_index"][picked])
        if len(task_ids) > 1:
            raise ValueError(
                f"{where} has rows of several tasks (task_index {task_ids.tolist()}); one task per episode"
            )
        task_id = int(task_ids[0])
        if task_id not in tasks:
            raise ValueError(
                f"{where} has task_index {task_id}, which {tasks_file} does not list (it lists {sorted(tasks)}): add "
                "the task there or correct the episode's task_index"
            )
        episode_columns = {k: v[picked] for k, v in columns.items()}
        check_episode(episode_columns, where)
        obs = np.concatenate([episode_columns[k] for k in keys], axis=1)
        task = by_task.setdefault(task_id, ImportedTask(tasks[task_id], [], {"task_index": task_id}))
        task.demos.append(Demo(obs, episode_columns[action_key], {"episode_index": episode}, where=where))
        task.info.setdefault("source_episodes", []).append(episode)
    rate = control_rate_hz if control_rate_hz is not None else info.get("fps")
    if not isinstance(rate, int | float) or rate <= 0:
        raise ValueError(f"{root}/meta/info.json has no positive fps: give the control rate with --control-rate-hz")
    manifest = {
        "source": {
            "kind": "lerobot",
            "path": str(root.resolve()),
            "codebase_version": version,
            "robot_type": info.get("robot_type"),
            "state_keys": keys,
            "action_key": action_key,
            "tasks_file": str(tasks_file.relative_to(root)),
            "data_files": len(files),
        },
        "suite": root.resolve().name,
        "control_rate_hz": float(rate),
    }
    obs_keys = [(k, columns[k].shape[1]) for k in keys]
    imported = [by_task[i] for i in sorted(by_task)]
    state_names = [n for k in keys for n in slot_names(info, k, columns[k])]
    named = kinds_from_names(feature_names(info, action_key), state_names)
    return write_dataset(out, imported, fewshot_per_task, manifest, obs_keys, embodiment, choices, named)


def feature_names(info: dict, key: str) -> list[str] | None:
    """meta/info.json's names of a feature's values (a list, or LeRobot's {"motors": [...]}), None if it has none."""
    names = (info.get("features", {}).get(key) or {}).get("names")
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    return [str(n) for n in names] if isinstance(names, list) and all(isinstance(n, str) for n in names) else None


def slot_names(info: dict, key: str, values: np.ndarray) -> list[str | None]:
    """The names of a state column's values, None each where info.json names none (or of another count)."""
    names = feature_names(info, key)
    return list(names) if names is not None and len(names) == values.shape[1] else [None] * values.shape[1]
