"""One reader per demonstration file format, shared by every caller: `npz` (the training format and POST /adapt's
`observations`/`actions` pairs; `data/format.py` reads task files with it), `hdf5` (robomimic; `dmil import
robomimic`), `parquet` (LeRobot; `dmil import lerobot`). POST /adapt picks one by the file's extension
(`read_upload`), in a process of its own (server/reader_pool.py): libhdf5 and pyarrow parse untrusted bytes
there, not in the process that serves the robots. Each reader reads within a byte budget and raises only
InputError(code, detail), the detail naming the file. Importing this package loads neither h5py nor pyarrow."""

from __future__ import annotations

import importlib

from dmil_deploy.data.demos import Demo
from dmil_deploy.settings import InputError

EXTENSIONS = {".npz": "npz", ".hdf5": "hdf5", ".h5": "hdf5", ".parquet": "parquet"}
LIBRARIES = {  # format: (the library that reads it, the extra that installs it)
    "hdf5": ("h5py", "server"),
    "parquet": ("pyarrow", "import"),
}


def upload_format(filename: str) -> str:
    """The format of an upload, by its file name's extension (415 unsupported_media_type for another)."""
    for extension, kind in EXTENSIONS.items():
        if filename.lower().endswith(extension):
            return kind
    raise InputError("unsupported_media_type", f"upload an .npz, .hdf5 or .parquet file, not {filename!r:.80}")


def read_upload(data: bytes, filename: str, slots: list[tuple[str, int]], budget: int) -> list[Demo]:
    """The demonstrations of an uploaded file, read by its format's reader; `slots`: the model's observation
    slots (key, dim) in order, which an .hdf5 or .parquet file holds by name."""
    kind = upload_format(filename)
    if kind in LIBRARIES:
        library, extra = LIBRARIES[kind]
        try:
            importlib.import_module(library)
        except ImportError as err:
            raise InputError(
                "unsupported_media_type",
                f"no {library} here to read .{kind} (pip install 'dmil-deploy[{extra}]'): upload another format",
            ) from err
    if kind == "npz":
        from dmil_deploy.data.readers.npz import read_npz

        return read_npz(data, filename, budget)
    if kind == "hdf5":
        from dmil_deploy.data.readers.hdf5 import read_robomimic

        dims = dict(slots)
        return read_robomimic(data, list(dims), filename, budget, dims=dims, named_by="the model's obs_keys").demos
    from dmil_deploy.data.readers.parquet import read_episodes

    return read_episodes(data, slots, filename, budget)
