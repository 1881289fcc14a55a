"""The one reader per format (dmil_deploy/data/readers/) that `dmil import`, the training task files and POST /adapt
share: what one caller checks, every caller checks (no pickle, a header against its member's size, no link to
another file), and the HDF5 reader's budget is what it allocates (a float64 dataset read at float32, not first at
its stored width)."""

from __future__ import annotations

import io
import tracemalloc
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest

from dmil_deploy.data.format import read_task_file
from dmil_deploy.data.importers.robomimic import import_robomimic
from dmil_deploy.data.readers import read_upload
from dmil_deploy.data.readers.hdf5 import read_robomimic
from dmil_deploy.settings import InputError


def robomimic(path: Path, build=None, steps: int = 6) -> Path:
    """A two-demo robomimic file (obs/state 3 values, actions 2), `build(f)` changing it before it is closed."""
    with h5py.File(path, "w") as f:
        for i in range(2):
            g = f.create_group(f"data/demo_{i}")
            g["obs/state"], g["actions"] = np.zeros((steps, 3)), np.zeros((steps, 2))
        f["data"].attrs["env_args"] = '{"env_kwargs": {"control_freq": 10}}'
        if build:
            build(f)
    return path


def test_a_float64_dataset_is_read_at_float32_within_its_budget() -> None:
    values = 1_000_000
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        f["data/demo_0/obs/state"] = np.random.default_rng(0).normal(size=(values // 4, 4))  # float64
        f["data/demo_0/actions"] = np.zeros((values // 4, 2))
    data = buf.getvalue()
    budget = (values + values // 2) * 4  # the obs and the actions, at 4 bytes a value
    tracemalloc.start()
    demos = read_upload(data, "d.hdf5", [("state", 4)], budget)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert demos[0].observations.shape == (values // 4, 4)
    assert peak < 1.1 * budget, f"reading took {peak / budget:.2f}x the budget"  # 2x when read at float64 first
    with pytest.raises(InputError) as err:
        read_upload(data, "d.hdf5", [("state", 4)], budget - 4)
    assert err.value.code == "too_large" and "d.hdf5" in err.value.detail


def test_the_importer_refuses_links_and_external_data_as_uploads_are(tmp_path) -> None:
    robomimic(tmp_path / "o.hdf5")
    (tmp_path / "raw.bin").write_bytes(bytes(48))
    cases = {  # case: (what to add, the obs keys asked for, a word the detail must hold)
        "an external link": (
            lambda f: f.__setitem__("data/demo_0/obs/x", h5py.ExternalLink("other.hdf5", "/x")),
            "link",
        ),
        "a soft link": (lambda f: f.__setitem__("data/demo_0/obs/x", h5py.SoftLink("/data/demo_0/obs/state")), "link"),
        "a demo that is a dataset": (lambda f: f.create_dataset("data/demo_2", data=np.zeros(3)), "must be a group"),
        "external storage": (
            lambda f: f.create_dataset(
                "data/demo_0/obs/x", shape=(6, 1), dtype="f8", external=[(str(tmp_path / "raw.bin"), 0, 48)]
            ),
            "outside the file",
        ),
    }
    for case, (build, word) in cases.items():
        path = robomimic(tmp_path / "lift.hdf5", build)
        keys = ["state"] if case == "a demo that is a dataset" else ["state", "x"]
        with pytest.raises(InputError) as err:
            import_robomimic(path, tmp_path / "out", keys, progress=False)
        assert err.value.code == "malformed_hdf5" and "lift.hdf5" in err.value.detail, (case, err.value.detail)
        assert word in err.value.detail, (case, err.value.detail)
        with pytest.raises(InputError) as upload:
            read_upload(path.read_bytes(), "lift.hdf5", [(k, 3 if k == "state" else 1) for k in keys], 10**6)
        assert upload.value.code == "malformed_hdf5" and word in upload.value.detail, (case, upload.value.detail)


def test_the_mask_filter_and_a_demos_keys_read_the_same_for_every_caller(tmp_path) -> None:
    path = robomimic(tmp_path / "lift.hdf5", lambda f: f.__setitem__("mask/valid", np.array([b"demo_1"])))
    assert read_robomimic(path, ["state"], "lift.hdf5", filter_key="valid").names == ["demo_1"]
    with pytest.raises(InputError, match=r"lift.hdf5: data/demo_0/obs has no \['pos'\]; its obs keys are \['state'\]"):
        read_upload(path.read_bytes(), "lift.hdf5", [("pos", 3)], 10**6)


def npz_with(tmp_path: Path, name: str, payload: bytes) -> Path:
    """A task file whose member `name` is replaced by `payload`."""
    good = tmp_path / "good.npz"
    np.savez(good, observations=np.zeros((4, 3), np.float32), actions=np.zeros((4, 2), np.float32),
             episode_ends=np.array([2, 4]))  # fmt: skip
    bad = tmp_path / f"bad-{name}.npz"
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(bad, "w") as out:
        for item in src.infolist():
            out.writestr(item.filename, payload if item.filename == name else src.read(item))
    return bad


def test_a_task_file_gets_the_upload_checks(tmp_path) -> None:
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (10**9, 3)})
    pickled = io.BytesIO()
    np.save(pickled, np.array([{"a": 1}] * 4, dtype=object), allow_pickle=True)
    for member, payload, code in (
        ("observations.npy", header.getvalue() + bytes(48), "malformed_npz"),
        ("actions.npy", pickled.getvalue(), "pickle_refused"),
        ("episode_ends.npy", b"not numpy", "malformed_npz"),
    ):
        path = npz_with(tmp_path, member, payload)
        with pytest.raises(InputError) as err:
            read_task_file(path)
        assert err.value.code == code and str(path) in err.value.detail, err.value.detail
    assert [len(d) for d in read_task_file(tmp_path / "good.npz")] == [2, 2]
