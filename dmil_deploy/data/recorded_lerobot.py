"""Recorded episodes (dmil_deploy/data/recorded.py) as a LeRobotDataset v3.0 directory, written with pyarrow: the
layout `dmil import lerobot` reads (dmil_deploy/data/importers/lerobot.py), so that a recording can be imported,
inspected and posted to /adapt.

    meta/info.json                          codebase_version v3.0, fps = the robot's control rate, robot_type = its
                                            embodiment, features with the embodiment's slot and action names
    meta/tasks.parquet                      task_index, task (pandas reads the task as the index, as LeRobot does)
    meta/episodes/chunk-000/file-000.parquet  one row per episode: length, tasks, where its frames are
    data/chunk-000/file-000.parquet         one row per served act: observation.state, action (as served, float32),
                                            timestamp (frame_index / fps), frame_index, episode_index, index,
                                            task_index, and dmil.skill, dmil.version, dmil.stopped, dmil.compute_us;
                                            a model of several slots also a column per slot (what /adapt reads)

A stopped robot's frames (its hold actions, dmil.stopped true) are kept: drop them before adapting on a recording."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dmil_deploy.data.recorded import Episode

DATA = "data/chunk-000/file-000.parquet"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"
EXTRA = {"dmil.skill": "int64", "dmil.version": "int64", "dmil.stopped": "bool", "dmil.compute_us": "float32"}


def _vectors(values: np.ndarray) -> pa.FixedSizeListArray:
    flat = pa.array(np.ascontiguousarray(values, np.float32).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])


def _feature(dtype: str, shape: int, names: list[str] | None = None) -> dict:
    return {"dtype": dtype, "shape": [shape], "names": names}


def _pandas_index(table: pa.Table, index: str) -> pa.Table:
    """Mark `index` as the pandas index (LeRobot's tasks table: the task strings index task_index)."""
    kinds = {True: ("unicode", "object"), False: ("int64", "int64")}
    columns = [{"name": f.name, "field_name": f.name, "pandas_type": kinds[f.name == index][0],
                "numpy_type": kinds[f.name == index][1], "metadata": None} for f in table.schema]  # fmt: skip
    meta = {"index_columns": [index], "column_indexes": [], "columns": columns, "creator": {"library": "pyarrow"}}
    return table.replace_schema_metadata({b"pandas": json.dumps(meta).encode()})


def slot_columns(slots: list, obs: np.ndarray) -> dict[str, pa.Array]:
    """A column per observation slot (named as an upload holds it) beside observation.state, for a model of several
    slots: POST /adapt reads such a model's slots by name (dmil_deploy/data/readers/parquet.py)."""
    if len(slots) < 2 or sum(dim for _, dim in slots) != obs.shape[1]:
        return {}
    ends = np.cumsum([dim for _, dim in slots])
    return {str(k): _vectors(obs[:, end - dim : end]) for (k, dim), end in zip(slots, ends, strict=True)}


def write_lerobot(episodes: list[Episode], out: str | Path) -> Path:
    """Write the episodes (of one robot's model: the same names and control rate) as a dataset under `out`."""
    if not episodes or not all(len(e) for e in episodes):
        raise ValueError("a LeRobot dataset needs episodes with at least one frame each")
    first = episodes[0].meta
    fps = float(first["control_rate_hz"])
    if any(float(e.meta["control_rate_hz"]) != fps for e in episodes):
        raise ValueError("the episodes were recorded at different control rates: write them apart")
    out = Path(out)
    for sub in ("meta/episodes/chunk-000", "data/chunk-000"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    tasks = sorted({str(e.meta.get("task") or e.meta["robot_id"]) for e in episodes})
    task_of = {t: i for i, t in enumerate(tasks)}
    pq.write_table(_pandas_index(pa.table({"task_index": list(range(len(tasks))), "task": tasks}), "task"),
                   out / "meta/tasks.parquet")  # fmt: skip
    lengths = [len(e) for e in episodes]
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    episode_task = [task_of[str(e.meta.get("task") or e.meta["robot_id"])] for e in episodes]
    frame = np.concatenate([np.arange(n, dtype=np.int64) for n in lengths])
    data = {
        "observation.state": _vectors(np.concatenate([e.observations for e in episodes])),
        "action": _vectors(np.concatenate([e.actions for e in episodes])),
        "timestamp": pa.array((frame / fps).astype(np.float32)),
        "frame_index": pa.array(frame),
        "episode_index": pa.array(np.repeat(np.arange(len(episodes), dtype=np.int64), lengths)),
        "index": pa.array(np.arange(sum(lengths), dtype=np.int64)),
        "task_index": pa.array(np.repeat(np.array(episode_task, np.int64), lengths)),
        "dmil.skill": pa.array(np.concatenate([e.skills for e in episodes])),
        "dmil.version": pa.array(np.concatenate([e.versions for e in episodes])),
        "dmil.stopped": pa.array(np.concatenate([e.stopped for e in episodes])),
        "dmil.compute_us": pa.array(np.concatenate([e.compute_us for e in episodes]).astype(np.float32)),
    }
    data |= slot_columns(first.get("obs_slots") or [], np.concatenate(
        [e.observations for e in episodes]))  # fmt: skip
    pq.write_table(pa.table(data), out / DATA)
    pq.write_table(pa.table({
        "episode_index": list(range(len(episodes))), "tasks": [[tasks[t]] for t in episode_task], "length": lengths,
        "data/chunk_index": [0] * len(episodes), "data/file_index": [0] * len(episodes),
        "dataset_from_index": starts.tolist(), "dataset_to_index": (starts + lengths).tolist(),
        "meta/episodes/chunk_index": [0] * len(episodes), "meta/episodes/file_index": [0] * len(episodes),
    }), out / EPISODES)  # fmt: skip
    obs_names, act_names = first.get("obs_names"), first.get("act_names")
    obs_dim, act_dim = episodes[0].observations.shape[1], episodes[0].actions.shape[1]
    features = {
        "observation.state": _feature("float32", obs_dim, obs_names if len(obs_names or []) == obs_dim else None),
        "action": _feature("float32", act_dim, act_names if len(act_names or []) == act_dim else None),
        "timestamp": _feature("float32", 1), **{k: _feature("int64", 1) for k in
                                                 ("frame_index", "episode_index", "index", "task_index")},
        **{k: _feature(dtype, 1) for k, dtype in EXTRA.items()},
    }  # fmt: skip
    info = {
        "codebase_version": "v3.0", "robot_type": first.get("embodiment"), "fps": fps,
        "total_episodes": len(episodes), "total_frames": int(sum(lengths)), "total_tasks": len(tasks),
        "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
        "splits": {"train": f"0:{len(episodes)}"}, "video_path": None,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "features": features,
        "dmil": {"recorded_by": "dmil-server", "episodes": [e.meta.get("episode") for e in episodes],
                 "robot_id": first.get("robot_id"), "model": first.get("model"), "bundle": first.get("bundle")},
    }  # fmt: skip
    (out / "meta/info.json").write_text(json.dumps(info, indent=1))
    return out
