"""The LeRobot `.parquet` reader: a file of frames, each a row, the state and action columns fixed-length number
vectors, rows grouped into episodes by `episode_index` and ordered by `frame_index`. `dmil import lerobot` reads
every file of a dataset with `read_frames`; `POST /adapt` reads one file of episodes with `read_episodes`. Before
anything is decoded the file's metadata is checked against the budget (a run-length encoded column can decode to
far more than the file's size), and only the columns asked for are read (image and video columns are not)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from dmil_deploy.data.demos import Demo
from dmil_deploy.data.readers.common import Budget, failures_as
from dmil_deploy.settings import InputError

STATE, ACTION = "observation.state", "action"
INDEX_COLUMNS = ("episode_index", "frame_index", "task_index")
CODE = "malformed_parquet"


@dataclass
class Frames:
    values: dict[str, np.ndarray]  # {column: float32 (rows, dim)}
    index: dict[str, np.ndarray]  # {index column: int64 (rows,)}, those the file has (all of the required ones)
    rows: int


def read_frames(
    source: bytes | Path, keys: list[str], where: str, budget: int | None = None, index: tuple[str, ...] = (),
    hint: str = "",
) -> Frames:  # fmt: skip
    """The `keys` columns of a parquet file (bytes or a path) and its INDEX_COLUMNS, `index` of them required;
    `hint` ends the message of a missing column. Raises InputError naming `where`."""
    with failures_as(CODE, where):
        pf = pq.ParquetFile(pa.BufferReader(source) if isinstance(source, bytes) else source)
        names = pf.schema_arrow.names
        check_columns(names, [*keys, *index], where, hint)
        _check_claims(pf.metadata, Budget(budget, where))
        table = pf.read(columns=[*keys, *(c for c in INDEX_COLUMNS if c in names)])
        Budget(budget, where).take(table.nbytes, "its columns")
        values, found = table_frames(table, keys, where)
        return Frames(values, found, table.num_rows)


def _check_claims(meta: pq.FileMetaData, budget: Budget) -> None:
    """Every value a row group's column chunks claim, at 8 bytes each, before anything is decoded."""
    values = sum(
        meta.row_group(r).column(c).num_values for r in range(meta.num_row_groups) for c in range(meta.num_columns)
    )
    budget.take((values + meta.num_rows) * 8, f"the file, which claims {meta.num_rows} rows of {values} values,")


def read_episodes(source: bytes | Path, slots: list[tuple[str, int]], where: str, budget: int | None) -> list[Demo]:
    """One demonstration per `episode_index` (the whole file without that column): the observation the slots'
    columns concatenated in order, each of its slot's width. `observation.state` stands for a model of one slot
    whose column the file lacks; with several slots every one must be there, so that no feature is read in
    another order."""
    names = _schema_names(source, where)
    keys = [key for key, _ in slots]
    if len(slots) == 1 and keys[0] not in names and STATE in names:
        keys = [STATE]
    hint = f" (the model's observation slots are {[k for k, _ in slots]}: a column each, or {STATE!r} for one slot)"
    frames = read_frames(source, [*keys, ACTION], where, budget, hint=hint)
    if not frames.rows:
        raise InputError("empty", f"{where} has no rows")
    for key, (slot, dim) in zip(keys, slots, strict=True):
        width = frames.values[key].shape[1]
        if width != dim:
            detail = f"{where}: column {key!r} holds {width} values per row; slot {slot!r} has {dim}"
            raise InputError("bad_size", detail)
    obs = np.concatenate([frames.values[k] for k in keys], axis=1)
    return [
        Demo(obs[rows], frames.values[ACTION][rows], {"episode_index": e}, where=f"{where}: episode {e}")
        for e, rows in episodes(frames.index, frames.rows, where)
    ]


def _schema_names(source: bytes | Path, where: str) -> list[str]:
    with failures_as(CODE, where):
        return pq.read_schema(pa.BufferReader(source) if isinstance(source, bytes) else source).names


def check_columns(present: list[str], wanted: list[str], where: str, hint: str = "") -> None:
    missing = [c for c in wanted if c not in present]
    if missing:
        name = f"column {missing[0]!r}" if len(missing) == 1 else f"columns {missing}"
        listed = f"{present[:50]}{' and more' if len(present) > 50 else ''}"
        raise InputError(CODE, f"{where} has no {name}; its columns are {listed}{hint}")


def table_frames(table: pa.Table, keys: list[str], where: str) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """({key: float32 (rows, dim)} for each of `keys`, {name: int64 (rows,)} for each INDEX_COLUMNS the table has)."""
    values = {key: column_matrix(table.column(key), key, where) for key in keys}
    index = {}
    for name in INDEX_COLUMNS:
        if name in table.column_names:
            column = table.column(name)
            if column.null_count or not pa.types.is_integer(column.type):
                detail = f"{where}: column {name!r} must hold integers without nulls (it is {column.type})"
                raise InputError(CODE, detail)
            index[name] = column.to_numpy().astype(np.int64)
    return values, index


def column_matrix(column: pa.ChunkedArray, name: str, where: str) -> np.ndarray:
    """A column of fixed-length number vectors (or of numbers) as a float32 (rows, dim) matrix; nested vectors
    (rows, a, b) are flattened to a * b values per row."""
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    rows, width = len(array), 1
    while pa.types.is_list(array.type) or pa.types.is_large_list(array.type) or pa.types.is_fixed_size_list(array.type):
        if array.null_count:
            raise InputError(CODE, f"{where}: column {name!r} has empty (null) rows")
        lengths = pc.list_value_length(array).to_numpy(zero_copy_only=False)
        if len(lengths) and lengths.min() != lengths.max():
            odd = int(np.flatnonzero(lengths != lengths[0])[0])
            raise InputError(
                CODE,
                f"{where}: column {name!r} is ragged: row 0 holds {lengths[0]} values, row {odd} holds "
                f"{lengths[odd]}; every frame's vector must have the same length",
            )
        width *= int(lengths[0]) if len(lengths) else 0
        array = array.flatten()
    if array.null_count:
        raise InputError(CODE, f"{where}: column {name!r} has null values")
    if not (pa.types.is_floating(array.type) or pa.types.is_integer(array.type)):
        raise InputError(CODE, f"{where}: column {name!r} holds {column.type}, not numbers")
    return array.to_numpy(zero_copy_only=False).astype(np.float32).reshape(rows, width)


def episodes(index: dict[str, np.ndarray], rows: int, where: str) -> list[tuple[int, np.ndarray]]:
    """[(episode_index, its rows ordered by frame_index)], by episode_index; one episode (-1) without the column."""
    episode = index.get("episode_index", np.full(rows, -1, np.int64))
    frame = index.get("frame_index", np.arange(rows, dtype=np.int64))
    if not rows:
        return []
    order = np.lexsort((frame, episode))
    starts = np.flatnonzero(np.diff(episode[order], prepend=episode[order][:1] - 1))
    out = []
    for begin, end in zip(starts, [*starts[1:], rows], strict=True):
        picked = order[begin:end]
        repeated = np.flatnonzero(np.diff(frame[picked]) == 0)
        if len(repeated):
            twice = frame[picked[repeated[0]]]
            raise InputError(CODE, f"{where}: episode {episode[picked[0]]} has frame_index {twice} more than once")
        out.append((int(episode[picked[0]]), picked))
    return out
