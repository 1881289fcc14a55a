"""POST /adapt's uploads never answer 500 and never change what a robot serves: a fixed-seed mutation fuzz of a
valid file of each format (bytes flipped, blocks overwritten, truncated, spliced), read by the format's reader in
the adaptation worker; a worker that dies reading (as a native crash of libhdf5 or pyarrow would end it) costs that
request only. And a LeRobot file's state is read slot by slot, by name: never the same width in another order."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import signal
import time
from collections import Counter
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from server_harness import ServerProcess, http, multipart, post, wait_until
from serving import assert_unchanged, snapshot, tiny_demo

from dmil_deploy.algo.config import make_config
from dmil_deploy.client import open_session
from dmil_deploy.data.demos import Demo
from dmil_deploy.data.format import write_task_file
from dmil_deploy.deploy.bundle import initialised_bundle
from dmil_deploy.embodiments import generic

pytestmark = [pytest.mark.server]

MUTATIONS = 150  # of each format, from one seed
OBS = np.zeros(3, np.float32)
READER_CODES = ("malformed_npz", "malformed_hdf5", "malformed_parquet", "bad_dtype", "pickle_refused", "too_large")
STEPS0 = json.dumps({"steps": 0})  # an accepted mutation installs a new version quickly


@pytest.fixture(scope="module")
def server(tiny_bundle, tmp_path_factory):
    """The tiny model (one slot, `state`: 3) beside `two-slot` (slots `pos`: 2 and `vel`: 1, the same widths)."""
    root = tmp_path_factory.mktemp("fuzz")
    emb = dataclasses.replace(generic(3, 2), name="two-slot", obs_keys=(("pos", 2), ("vel", 1)))
    cfg = make_config("synthetic", hidden=16, depth=2, adapt={"steps": 20, "lr": 0.05})
    two = initialised_bundle(root / "two-slot", cfg, emb, obs_bound=1.0)
    srv = ServerProcess([tiny_bundle, str(two)], root / "s", extra=["--max-body-mb", "1"]).wait_ready()
    yield srv
    srv.stop()


def upload(srv, robot_id: str, model: str, filename: str, data: bytes) -> tuple[int, dict]:
    body, ctype = multipart({"robot_id": robot_id, "model": model, "settings": STEPS0}, filename, data)
    return post(srv, "/adapt", body, ctype)


def valid_files(tmp_path: Path) -> dict[str, bytes]:
    """One valid file of each format for the tiny model: two demonstrations of 12 and 20 steps."""
    demos = [tiny_demo(0, 12), tiny_demo(1, 20)]
    write_task_file(tmp_path / "task.npz", [Demo(o, a) for o, a in demos])
    with h5py.File(tmp_path / "lift.hdf5", "w") as f:
        for i, (obs, act) in enumerate(demos):
            g = f.create_group(f"data/demo_{i}")
            g["obs/state"], g["actions"], g["states"] = obs.astype(np.float64), act, np.zeros((len(act), 9))
            g.attrs["num_samples"] = len(act)
        f["data"].attrs["env_args"] = json.dumps({"env_name": "Lift", "env_kwargs": {"control_freq": 20}})
        f["mask/train"] = np.array([b"demo_0", b"demo_1"])
    buf = io.BytesIO()
    pq.write_table(lerobot_table(demos, "observation.state"), buf)
    return {
        "task.npz": (tmp_path / "task.npz").read_bytes(),
        "lift.hdf5": (tmp_path / "lift.hdf5").read_bytes(),
        "episode_000000.parquet": buf.getvalue(),
    }


def lerobot_table(demos: list[tuple[np.ndarray, np.ndarray]], *state: str) -> pa.Table:
    """Episodes as LeRobot writes them; the state split into columns named `state` (widths 3, or 2 and 1)."""
    obs, act = np.concatenate([o for o, _ in demos]), np.concatenate([a for _, a in demos])
    widths = [3] if len(state) == 1 else [2, 1]
    cuts = np.split(obs, np.cumsum(widths)[:-1], axis=1)
    columns = {
        key: pa.array(part.tolist(), pa.list_(pa.float32(), w))
        for key, part, w in zip(state, cuts, widths, strict=True)
    }
    return pa.table({
        **columns,
        "action": pa.array(act.tolist(), pa.list_(pa.float32(), 2)),
        "episode_index": np.concatenate([np.full(len(o), e) for e, (o, _) in enumerate(demos)]),
        "frame_index": np.concatenate([np.arange(len(o)) for o, _ in demos]),
    })  # fmt: skip


def mutate(data: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    """One mutation: bits flipped, a block overwritten (random bytes or zeros), truncated, or a block of the file
    spliced in elsewhere."""
    d, n = bytearray(data), len(data)
    how = ("flip", "overwrite", "truncate", "splice")[rng.integers(4)]
    if how == "flip":
        for at in rng.integers(n, size=rng.integers(1, 9)):
            d[at] ^= 1 << int(rng.integers(8))
    elif how == "overwrite":
        at, size = int(rng.integers(n)), int(rng.integers(1, 257))
        block = rng.bytes(size) if rng.integers(2) else bytes(size)
        d[at : at + size] = block[: len(d[at : at + size])]
    elif how == "truncate":
        d = d[: rng.integers(n)]
    else:
        src, dst, size = int(rng.integers(n)), int(rng.integers(n)), int(rng.integers(1, 513))
        d[dst:dst] = data[src : src + size]
    return how, bytes(d)


def test_mutated_uploads_get_a_4xx_and_leave_the_robot_as_it_was(server, tmp_path) -> None:
    files = valid_files(tmp_path)
    session = open_session([server.zenoh_endpoint])
    for filename, data in files.items():  # each valid file adapts
        status, got = upload(server, "fuzz", "tiny", filename, data)
        assert status == 200, (filename, got)
    before = snapshot(session, "fuzz", OBS)
    rng, outcomes, start = np.random.default_rng(35), Counter(), time.monotonic()
    for filename, data in files.items():
        for _ in range(MUTATIONS):
            how, mutated = mutate(data, rng)
            status, got = upload(server, "fuzz", "tiny", filename, mutated)
            code = got.get("error", "ok")
            outcomes[(filename.rsplit(".", 1)[1], status, code)] += 1
            assert status < 500 or code == "adaptation_failed", (filename, how, got)
            if code in READER_CODES:
                assert filename in got["detail"], (filename, how, got)
            if status == 200:
                assert got["version"] == before[1] + 1, got
                before = snapshot(session, "fuzz", OBS)
            else:
                assert_unchanged(session, "fuzz", OBS, before)
    elapsed = time.monotonic() - start
    print(f"\n{3 * MUTATIONS} mutations in {elapsed:.1f} s:")
    for (fmt, status, code), count in sorted(outcomes.items()):
        print(f"  {fmt:8} {status} {code:22} {count}")
    assert http(server, "/v2/health/live")[0] == 200
    session.close()


def reader_pid(server_pid: int) -> int | None:
    """The server's upload reader: its spawned child (multiprocessing's spawn_main) that has not loaded torch, as
    the adaptation workers have."""
    for task in Path(f"/proc/{server_pid}/task").iterdir():
        try:  # a thread or a child may end between the listing and the read: it is not the reader then
            for pid in (task / "children").read_text().split():
                spawned = b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()
                if spawned and "libtorch" not in Path(f"/proc/{pid}/maps").read_text():
                    return int(pid)
        except (FileNotFoundError, ProcessLookupError):
            continue
    return None


def test_a_reader_that_dies_costs_that_upload_only(server, tmp_path) -> None:
    files = valid_files(tmp_path)
    session = open_session([server.zenoh_endpoint])
    assert upload(server, "crash", "tiny", "lift.hdf5", files["lift.hdf5"])[0] == 200
    before = snapshot(session, "crash", OBS)
    pid = reader_pid(server.proc.pid)
    os.kill(pid, signal.SIGKILL)  # what a segfault or an abort in libhdf5 or pyarrow does to it
    assert wait_until(lambda: reader_pid(server.proc.pid) != pid)
    status, got = upload(server, "crash", "tiny", "lift.hdf5", files["lift.hdf5"])
    assert (status, got["error"]) == (500, "adaptation_failed") and "lift.hdf5" in got["detail"], got
    assert_unchanged(session, "crash", OBS, before)
    status, got = upload(server, "crash", "tiny", "lift.hdf5", files["lift.hdf5"])  # a new reader reads it
    assert status == 200 and got["version"] == before[1] + 1, got
    session.close()


def test_a_lerobot_state_is_read_slot_by_slot(server) -> None:
    demos = [tiny_demo(3, 15)]
    cases = {  # case: (the table, its status and code, a word of the detail)
        "observation.state for two slots": (
            lerobot_table(demos, "observation.state"),
            422,
            "malformed_parquet",
            "'pos'",
        ),
        "the slots' widths swapped": (lerobot_table(demos, "vel", "pos"), 422, "bad_size", "slot 'pos' has 2"),
    }
    for case, (table, status, code, word) in cases.items():
        buf = io.BytesIO()
        pq.write_table(table, buf)
        got_status, got = upload(server, "slots", "two-slot", "episode_000000.parquet", buf.getvalue())
        assert (got_status, got["error"]) == (status, code) and word in got["detail"], (case, got)
    buf = io.BytesIO()
    pq.write_table(lerobot_table(demos, "pos", "vel"), buf)
    got_status, got = upload(server, "slots", "two-slot", "episode_000000.parquet", buf.getvalue())
    assert got_status == 200, got
