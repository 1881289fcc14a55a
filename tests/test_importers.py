"""`dmil import lerobot|robomimic`: tiny datasets written with the formats' own libraries (pyarrow for LeRobot v2.1
and v3.0, h5py for robomimic with its standard extra members) come back exactly, grouped by task, with the manifest
`dmil train --data` reads, and every malformed dataset is refused with a message that names the file and what to
do. Then POST /adapt takes the same formats: a training-format .npz (several episodes), a LeRobot episode .parquet
and a standard robomimic .hdf5, and refuses their malformed variants with a 4xx."""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from server_harness import multipart, npz_bytes, post
from serving import tiny_demo

from dmil_deploy.cli import main
from dmil_deploy.data.format import read_manifest, read_task_file, write_task_file
from dmil_deploy.data.importers.common import ImportChoices
from dmil_deploy.data.importers.lerobot import import_lerobot
from dmil_deploy.data.importers.robomimic import import_robomimic

pytestmark = []  # the import tests need neither a server nor a simulator; the upload tests are marked `server`

TASKS = {0: "Pick up the cube", 1: "open the drawer / door", 2: "pick up the cube!"}  # 0 and 2 share a slug
SLUGS = {0: "pick-up-the-cube", 1: "open-the-drawer-door", 2: "pick-up-the-cube-2"}
EPISODE_TASKS = [0, 1, 0, 2, 1, 0, 2]  # episode i's task_index
FPS = 15


def episode(i: int, steps: int | None = None) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(i)
    steps = steps or 5 + i
    return {
        "observation.state": rng.normal(size=(steps, 4)).astype(np.float32),
        "observation.environment_state": rng.normal(size=(steps, 2)).astype(np.float32),
        "action": rng.uniform(-1, 1, (steps, 3)).astype(np.float32),
    }


def frames_table(episodes: dict[int, dict[str, np.ndarray]], fixed: bool, start: int = 0) -> pa.Table:
    """The frames of some episodes as LeRobot writes them: vectors as lists, the index columns, a timestamp and an
    image column (which the importer must not need)."""
    rows = {k: [] for k in ("observation.state", "observation.environment_state", "action")}
    index = {k: [] for k in ("episode_index", "frame_index", "task_index", "index", "timestamp")}
    for e, arrays in episodes.items():
        for t in range(len(arrays["action"])):
            for k in rows:
                rows[k].append(arrays[k][t].tolist())
            index["episode_index"].append(e)
            index["frame_index"].append(t)
            index["task_index"].append(EPISODE_TASKS[e] if e < len(EPISODE_TASKS) else 0)
            index["index"].append(start + len(index["index"]))
            index["timestamp"].append(t / FPS)
    columns = {
        k: pa.array(v, pa.list_(pa.float32(), len(v[0])) if fixed else pa.list_(pa.float32())) for k, v in rows.items()
    }
    columns |= {k: pa.array(v, pa.float32() if k == "timestamp" else pa.int64()) for k, v in index.items()}
    columns["observation.images.top"] = pa.array([b"\x89PNG not read"] * len(index["index"]), pa.binary())
    return pa.table(columns)


# An SO-100's motors as LeRobot names them: each action an absolute target of the joint the state reads by that name
STATE_NAMES = ["shoulder_pan.pos", "elbow_flex.pos", "wrist_roll.pos", "gripper.pos"]
ACTION_NAMES = ["shoulder_pan.pos", "elbow_flex.pos", "gripper.pos"]


def lerobot_dataset(
    root: Path, version: str, episodes: dict[int, dict[str, np.ndarray]], tasks=TASKS, named: bool = True
) -> Path:
    """A LeRobotDataset directory: v2.1 one parquet file per episode and meta/tasks.jsonl; v3.0 two files holding
    several episodes each (rows shuffled: the importer orders them by frame_index) and meta/tasks.parquet as
    pandas writes it (the task strings as the index). `named`: info.json names the motors, as an SO-100's does."""
    (root / "meta").mkdir(parents=True)
    info = {"codebase_version": version, "robot_type": "so100", "fps": FPS, "total_episodes": len(episodes)}
    if named:
        info["features"] = {
            "observation.state": {"dtype": "float32", "shape": [4], "names": STATE_NAMES},
            "action": {"dtype": "float32", "shape": [3], "names": ACTION_NAMES},
        }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    data = root / "data" / "chunk-000"
    data.mkdir(parents=True)
    if version.startswith("v2"):
        (root / "meta" / "tasks.jsonl").write_text(
            "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in tasks.items())
        )
        lines = [
            {"episode_index": e, "tasks": [tasks.get(EPISODE_TASKS[e], "")], "length": len(a["action"])}
            for e, a in episodes.items()
        ]
        (root / "meta" / "episodes.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
        for e, arrays in episodes.items():
            pq.write_table(frames_table({e: arrays}, fixed=False), data / f"episode_{e:06d}.parquet")
    else:
        table = pa.table({"task_index": list(tasks), "__index_level_0__": list(tasks.values())})
        pandas = {"index_columns": ["__index_level_0__"], "columns": []}
        pq.write_table(table.replace_schema_metadata({b"pandas": json.dumps(pandas)}), root / "meta" / "tasks.parquet")
        keys = sorted(episodes)
        for n, part in enumerate((keys[: len(keys) // 2], keys[len(keys) // 2 :])):
            table = frames_table({e: episodes[e] for e in part}, fixed=True)
            shuffled = np.random.default_rng(n).permutation(table.num_rows)
            pq.write_table(table.take(pa.array(shuffled)), data / f"file-{n:03d}.parquet")
    return root


EPISODES = {e: episode(e) for e in range(len(EPISODE_TASKS))}


# ---------------------------------------------------------------------------------------------- LeRobot


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_a_lerobot_dataset_comes_back_exactly_grouped_by_task(tmp_path, version) -> None:
    src = lerobot_dataset(tmp_path / "so100_pick", version, EPISODES)
    out = tmp_path / "out"
    assert main(["import", "lerobot", str(src), "--out", str(out), "--fewshot-per-task", "1"]) == 0
    manifest = read_manifest(out)
    for task_index, slug in SLUGS.items():
        mine = [e for e, t in enumerate(EPISODE_TASKS) if t == task_index]  # in episode order
        train, fewshot = read_task_file(out / "train" / f"{slug}.npz"), read_task_file(out / "fewshot" / f"{slug}.npz")
        assert len(train) == len(mine) - 1 and len(fewshot) == 1
        for demo, e in zip(train + fewshot, mine, strict=True):
            np.testing.assert_array_equal(demo.observations, EPISODES[e]["observation.state"])
            np.testing.assert_array_equal(demo.actions, EPISODES[e]["action"])
        with np.load(out / "train" / f"{slug}.npz", allow_pickle=False) as f:
            assert f["episode_ends"].tolist() == np.cumsum([len(EPISODES[e]["action"]) for e in mine[:-1]]).tolist()
        entry = manifest["tasks"][slug]
        assert (entry["task"], entry["task_index"], entry["source_episodes"]) == (TASKS[task_index], task_index, mine)
        assert entry["episodes"] == len(mine) - 1 and entry["fewshot_episodes"] == 1
        assert entry["steps"] == sum(len(EPISODES[e]["action"]) for e in mine[:-1])
    actions = np.concatenate([a["action"] for a in EPISODES.values()])
    assert manifest["format"] == "dmil-demos/1" and (manifest["env"], manifest["suite"]) == ("custom", "so100_pick")
    assert manifest["source"]["kind"] == "lerobot" and manifest["source"]["codebase_version"] == version
    assert manifest["source"]["path"] == str(src.resolve())
    assert (manifest["obs_dim"], manifest["act_dim"], manifest["control_rate_hz"]) == (4, 3, float(FPS))
    assert manifest["obs_keys"] == [{"key": "observation.state", "dim": 4}]
    low, high = actions.min(0).astype(float), actions.max(0).astype(float)
    assert np.allclose(manifest["act_low"], low - 0.1 * (high - low), rtol=0, atol=1e-12)  # the data range, widened
    assert np.allclose(manifest["act_high"], high + 0.1 * (high - low), rtol=0, atol=1e-12)
    assert manifest["act_bounds_from"] == ["data range +0.1 of it"] * 3
    # the motors' names say what the actions are: absolute targets, each read by the state column of its name
    assert manifest["action_kinds"] == ["absolute"] * 3 and manifest["action_readings"] == [0, 1, 3]
    assert manifest["action_kinds_from"] == "the dataset's channel names"
    assert manifest["split"] == {"train": sorted(SLUGS.values()), "test": []}
    assert manifest["embodiment"] is None and sorted(manifest["tasks"]) == sorted(SLUGS.values())


def test_state_keys_are_concatenated_in_order_and_the_result_trains(tmp_path) -> None:
    src = lerobot_dataset(tmp_path / "ds", "v2.1", EPISODES)
    out = tmp_path / "out"
    keys = ["observation.environment_state", "observation.state"]
    manifest = import_lerobot(src, out, state_keys=keys, embodiment="my-arm/2", progress=False)
    assert manifest["obs_keys"] == [{"key": keys[0], "dim": 2}, {"key": keys[1], "dim": 4}]
    assert manifest["embodiment"] == "my-arm/2" and manifest["obs_dim"] == 6
    demos = read_task_file(out / "train" / f"{SLUGS[1]}.npz")
    np.testing.assert_array_equal(demos[0].observations, np.concatenate([EPISODES[1][k] for k in keys], axis=1))
    # what `dmil train --data` reads of it: the split, the bounds and the control rate
    from dmil_deploy.train.checkpoint import load_checkpoint

    manifest["embodiment"] = None  # my-arm/2 is no embodiment this process knows; training would ask for its file
    (out / "manifest.json").write_text(json.dumps(manifest))
    args = ["train", "--data", str(out), "--out", str(tmp_path / "ckpt"), "--preset", "synthetic", "--steps", "2"]
    assert main([*args, "--hidden", "8", "--window", "4"]) == 0
    ckpt = load_checkpoint(tmp_path / "ckpt")
    assert sorted(ckpt.tasks) == sorted(SLUGS.values()) and ckpt.control_rate_hz == float(FPS)
    assert (ckpt.obs_dim, ckpt.act_dim) == (6, 3)
    np.testing.assert_allclose(ckpt.act_low, manifest["act_low"], rtol=0, atol=0)
    # the motors are absolute targets, each read by the state value of its name (after environment_state's two)
    assert manifest["action_kinds"] == ["absolute"] * 3 and manifest["action_readings"] == [2, 3, 5]
    with pytest.warns(UserWarning, match="exporting for 'generic'"):
        assert main(["export", str(tmp_path / "ckpt"), "--out", str(tmp_path / "bundle")]) == 0
    channels = json.loads((tmp_path / "bundle" / "spec.json").read_text())["channels"]
    assert channels["kinds"] == ["absolute"] * 3 and channels["readings"] == [2, 3, 5]  # the bundle holds there


def test_action_kinds_are_never_guessed_and_heldout_tasks_stay_out_of_training(tmp_path, monkeypatch) -> None:
    unnamed = lerobot_dataset(tmp_path / "unnamed", "v2.1", EPISODES, named=False)
    with pytest.raises(ValueError, match=r"not recorded in the dataset: give --action-kinds"):
        import_lerobot(unnamed, tmp_path / "o1", progress=False)
    with pytest.raises(ValueError, match=r"--action-readings: give one observation dimension per absolute channel"):
        import_lerobot(unnamed, tmp_path / "o2", progress=False, choices=ImportChoices(["absolute"]))
    named = lerobot_dataset(tmp_path / "named", "v2.1", EPISODES)
    with pytest.raises(ValueError, match=r"channel 0: the dataset names it as absolute, but --action-kinds says velo"):
        import_lerobot(named, tmp_path / "o3", progress=False, choices=ImportChoices(["velocity"]))
    kinds = ["delta", "delta", "gripper"]
    out = tmp_path / "held"
    cli = ["import", "lerobot", str(unnamed), "--out", str(out), "--action-kinds", *kinds, "--heldout", TASKS[1]]
    assert main(cli) == 0
    manifest = read_manifest(out)
    assert manifest["action_kinds"] == kinds and manifest["action_kinds_from"] == "--action-kinds"
    assert manifest["split"] == {"train": [SLUGS[0], SLUGS[2]], "test": [SLUGS[1]]}
    assert not (out / "train" / f"{SLUGS[1]}.npz").exists()  # the held-out task: every episode in fewshot/
    assert len(read_task_file(out / "fewshot" / f"{SLUGS[1]}.npz")) == EPISODE_TASKS.count(1)
    with pytest.raises(ValueError, match=r"--heldout: no task \['no such task'\]"):
        import_lerobot(unnamed, tmp_path / "o4", progress=False, choices=ImportChoices(kinds, heldout=["no such task"]))
    # an embodiment file declaring kinds and physical limits: the kinds and the bounds come from it
    arm = {"format": "dmil-embodiment/1", "name": "test-so-arm", "version": 1,
           "observation": [{"key": "observation.state", "dim": 4}],
           "actions": [{"name": "pan", "kind": "absolute", "reading": "observation.state[0]", "low": -3.0, "high": 3.0},
                       {"name": "lift", "kind": "absolute", "reading": "observation.state[1]"},
                       {"name": "grip", "kind": "gripper", "low": -1.0, "high": 1.0}],
           "hold_action": [None, None, -1.0]}  # fmt: skip
    (tmp_path / "arm.json").write_text(json.dumps(arm))
    monkeypatch.chdir(tmp_path)  # --embodiment is a path relative to where the command runs, not to the data
    assert main(["import", "lerobot", str(unnamed), "--out", "emb", "--embodiment", "arm.json"]) == 0
    manifest = read_manifest(tmp_path / "emb")
    assert manifest["action_kinds"] == ["absolute", "absolute", "gripper"]
    assert manifest["action_readings"] == [0, 1, None]
    assert manifest["act_low"][0] == -3.0 and manifest["act_high"][2] == 1.0
    assert manifest["act_bounds_from"] == ["embodiment limits", "data range +0.1 of it", "embodiment limits"]
    manifest["embodiment"] = None
    (tmp_path / "emb" / "manifest.json").write_text(json.dumps(manifest))
    train = ["train", "--data", "emb", "--out", "run", "--preset", "synthetic", "--steps", "1", "--hidden", "8"]
    assert main([*train, "--embodiment", "arm.json", "--window", "4"]) == 0  # arm.json here, not emb/arm.json
    from dmil_deploy.train.checkpoint import load_checkpoint

    ckpt = load_checkpoint(tmp_path / "run")
    assert ckpt.extra["embodiment"] == "test-so-arm/1" and ckpt.act_low[0] == -3.0


def bad_value(e: int, key: str = "action") -> dict[int, dict]:
    broken = {k: dict(v) for k, v in EPISODES.items()}
    broken[e][key] = broken[e][key].copy()
    broken[e][key][2, 1] = np.nan
    return broken


def ragged(root: Path) -> None:
    """Episode 1's state vectors: 4 values per frame, but 3 in its last frame."""
    path = root / "data" / "chunk-000" / "episode_000001.parquet"
    table = pq.read_table(path)
    states = table.column("observation.state").to_pylist()
    states[-1] = states[-1][:3]
    table = table.set_column(0, "observation.state", pa.array(states, pa.list_(pa.float32())))
    pq.write_table(table, path)


def set_column(root: Path, name: str, values: list) -> None:
    path = root / "data" / "chunk-000" / "episode_000001.parquet"
    table = pq.read_table(path)
    table = table.set_column(table.column_names.index(name), name, pa.array(values, pa.int64()))
    pq.write_table(table, path)


E_LEROBOT = {  # case: (what to break, the words the error must say)
    "no meta/info.json": (lambda r: (r / "meta" / "info.json").unlink(), ["meta/info.json", "root"]),
    "no parquet files": (
        lambda r: [p.unlink() for p in (r / "data").rglob("*.parquet")], ["data: no .parquet files", "chunk-XXX"]
    ),
    "unknown codebase version": (
        lambda r: (r / "meta" / "info.json").write_text('{"codebase_version": "v1.6", "fps": 10}'), ["v1.6", "v2.1"]
    ),
    "ragged state vectors": (ragged, ["episode_000001.parquet", "'observation.state' is ragged", "row 5 holds 3"]),
    "an unknown task_index": (
        lambda r: set_column(r, "task_index", [7] * 6),
        ["episode_000001.parquet: episode 1", "task_index 7", "tasks.jsonl"],
    ),
    "an episode of one frame": (
        lambda r: set_column(r, "episode_index", [1] * 5 + [9]), ["episode 9 has 1 frame", "at least 2"]
    ),
}  # fmt: skip


@pytest.mark.parametrize("case", list(E_LEROBOT))
def test_a_malformed_lerobot_dataset_is_refused_with_what_to_do(tmp_path, case) -> None:
    breaker, words = E_LEROBOT[case]
    src = lerobot_dataset(tmp_path / "ds", "v2.1", EPISODES)
    breaker(src)
    with pytest.raises(ValueError) as err:
        import_lerobot(src, tmp_path / "out", progress=False)
    for word in words:
        assert word in str(err.value), str(err.value)
    assert not (tmp_path / "out" / "manifest.json").exists()


def test_a_missing_column_a_nan_and_a_non_empty_out_are_refused(tmp_path) -> None:
    src = lerobot_dataset(tmp_path / "ds", "v2.1", EPISODES)
    with pytest.raises(ValueError, match=r"episode_000000.parquet has no column 'obs'; its columns are \[.*'action'"):
        import_lerobot(src, tmp_path / "out", state_keys=["obs"], progress=False)
    nan = lerobot_dataset(tmp_path / "nan", "v3.0", bad_value(4))
    with pytest.raises(ValueError, match=r"file-001.parquet: episode 4: action holds NaN or inf .* frame 2, value 1"):
        import_lerobot(nan, tmp_path / "out", progress=False)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match=r"is not empty.*--force"):
        import_lerobot(src, tmp_path / "full", progress=False)
    assert import_lerobot(src, tmp_path / "full", force=True, progress=False)["split"]["train"]
    assert (tmp_path / "full" / "notes.txt").read_text() == "mine"  # --force replaces the layout's files only
    assert main(["import", "lerobot", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2


# ---------------------------------------------------------------------------------------------- robomimic


def robomimic_file(path: Path, demos: dict[str, int], env_args: dict | None = None) -> dict[str, dict]:
    """A robomimic HDF5 as its tools write it: data/<demo>/{obs, next_obs, actions, states, rewards, dones} with
    num_samples, data.attrs total and env_args, and mask/<filter> lists. Returns each demo's arrays."""
    arrays = {}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for n, (name, steps) in enumerate(demos.items()):
            rng = np.random.default_rng(n)
            a = {
                "robot0_eef_pos": rng.normal(size=(steps, 3)),
                "robot0_eef_quat": rng.normal(size=(steps, 4)).astype(np.float32),
                "object": rng.normal(size=(steps, 2, 5)),
                "actions": rng.uniform(-1, 1, (steps, 7)),
            }
            g = data.create_group(name)
            g.attrs["num_samples"] = steps
            for key in ("robot0_eef_pos", "robot0_eef_quat", "object"):
                g[f"obs/{key}"] = a[key]
                g[f"next_obs/{key}"] = a[key]
            g["obs/agentview_image"] = np.zeros((steps, 8, 8, 3), np.uint8)
            g["actions"], g["states"] = a["actions"], rng.normal(size=(steps, 32))
            g["rewards"], g["dones"] = np.zeros(steps), np.zeros(steps, np.int64)
            arrays[name] = a
        data.attrs["total"] = sum(demos.values())
        if env_args is not None:
            data.attrs["env_args"] = json.dumps(env_args)
        names = list(demos)
        f["mask/train"] = np.array([n.encode() for n in names[:-1]])
        f["mask/valid"] = np.array([names[-1].encode()])
    return arrays


CONTROLLER = {"type": "BASIC", "body_parts": {"right": {"type": "OSC_POSE", "input_type": "delta", "gripper": {}}}}
ENV_ARGS = {"env_name": "Lift", "env_version": "1.5.2", "type": 1,
            "env_kwargs": {"control_freq": 20, "robots": ["x"], "controller_configs": CONTROLLER}}  # fmt: skip
KEYS = ["robot0_eef_quat", "robot0_eef_pos", "object"]


def expected_obs(a: dict) -> np.ndarray:
    return np.concatenate([np.asarray(a[k], np.float32).reshape(len(a["actions"]), -1) for k in KEYS], axis=1)


def test_a_robomimic_file_comes_back_exactly_in_numeric_demo_order(tmp_path) -> None:
    arrays = robomimic_file(tmp_path / "lift_ph.hdf5", {"demo_10": 6, "demo_2": 5, "demo_1": 4, "demo_0": 3}, ENV_ARGS)
    out = tmp_path / "out"
    args = ["import", "robomimic", str(tmp_path / "lift_ph.hdf5"), "--out", str(out), "--obs-keys", *KEYS]
    assert main([*args, "--task", "Lift (ph)", "--fewshot-per-task", "1"]) == 0
    order = ["demo_0", "demo_1", "demo_2", "demo_10"]
    demos = read_task_file(out / "train" / "lift-ph.npz") + read_task_file(out / "fewshot" / "lift-ph.npz")
    for demo, name in zip(demos, order, strict=True):
        np.testing.assert_array_equal(demo.observations, expected_obs(arrays[name]))
        np.testing.assert_array_equal(demo.actions, arrays[name]["actions"].astype(np.float32))
    manifest = read_manifest(out)
    assert manifest["obs_keys"] == [{"key": k, "dim": d} for k, d in zip(KEYS, (4, 3, 10), strict=True)]
    assert (manifest["obs_dim"], manifest["act_dim"], manifest["control_rate_hz"]) == (17, 7, 20.0)
    assert manifest["source"]["kind"] == "robomimic" and manifest["source"]["env_name"] == "Lift"
    assert manifest["split"] == {"train": ["lift-ph"], "test": []} and manifest["suite"] == "lift_ph"
    task = manifest["tasks"]["lift-ph"]
    assert (task["task"], task["source_demos"], task["episodes"], task["steps"]) == ("Lift (ph)", order, 3, 12)
    actions = np.concatenate([arrays[n]["actions"] for n in order]).astype(np.float32).astype(float)
    low, high = actions.min(0), actions.max(0)
    assert np.allclose(manifest["act_low"], low - 0.1 * (high - low), rtol=0, atol=1e-12)  # the data range, widened
    assert np.allclose(manifest["act_high"], high + 0.1 * (high - low), rtol=0, atol=1e-12)
    # robosuite's OSC_POSE controller (env_args): six displacements, then the gripper
    assert manifest["action_kinds"] == ["delta"] * 6 + ["gripper"] and manifest["action_readings"] == [None] * 7
    with np.load(out / "train" / "lift-ph.npz", allow_pickle=False) as f:
        assert f["episode_ends"].tolist() == [3, 7, 12]
    only = import_robomimic(tmp_path / "lift_ph.hdf5", tmp_path / "valid", KEYS, filter_key="valid", progress=False)
    assert only["tasks"]["lift_ph"]["source_demos"] == ["demo_0"]  # mask/valid: the last demo written


def test_several_robomimic_files_are_several_tasks(tmp_path) -> None:
    lift = robomimic_file(tmp_path / "lift.hdf5", {"demo_0": 3, "demo_1": 4}, ENV_ARGS)
    can = robomimic_file(tmp_path / "can.hdf5", {"demo_0": 5}, ENV_ARGS)
    out = tmp_path / "out"
    files = [str(tmp_path / "lift.hdf5"), str(tmp_path / "can.hdf5")]
    assert main(["import", "robomimic", *files, "--out", str(out), "--obs-keys", *KEYS]) == 0
    manifest = read_manifest(out)
    assert manifest["split"]["train"] == ["can", "lift"] and manifest["source"]["path"] == [
        str(Path(f).resolve()) for f in files
    ]
    np.testing.assert_array_equal(
        read_task_file(out / "train" / "can.npz")[0].observations, expected_obs(can["demo_0"])
    )
    np.testing.assert_array_equal(
        read_task_file(out / "train" / "lift.npz")[1].actions, lift["demo_1"]["actions"].astype(np.float32)
    )
    with pytest.raises(ValueError, match="--task names the task of one file"):
        import_robomimic(files, tmp_path / "o", KEYS, task="pick", progress=False)
    (tmp_path / "slow").mkdir()
    robomimic_file(tmp_path / "slow" / "lift.hdf5", {"demo_0": 3}, {**ENV_ARGS, "env_kwargs": {"control_freq": 10}})
    with pytest.raises(ValueError, match=r"different control rates \[10, 20\]"):
        import_robomimic([files[1], tmp_path / "slow" / "lift.hdf5"], tmp_path / "o2", KEYS, progress=False)
    with pytest.raises(ValueError, match="the same name"):
        import_robomimic([files[0], tmp_path / "slow" / "lift.hdf5"], tmp_path / "o3", KEYS, progress=False)


def test_a_malformed_robomimic_file_is_refused_with_what_to_do(tmp_path) -> None:
    path = tmp_path / "can.hdf5"
    robomimic_file(path, {"demo_0": 4, "demo_1": 4})
    with pytest.raises(
        ValueError, match=r"can.hdf5: data.attrs\['env_args'\] gives no control rate.*--control-rate-hz"
    ):
        import_robomimic(path, tmp_path / "out", KEYS, progress=False)
    with pytest.raises(ValueError, match=r"what the 7 action channels command is not recorded.*--action-kinds"):
        import_robomimic(path, tmp_path / "out", KEYS, control_rate_hz=10, progress=False)  # no controller named
    kinds = ImportChoices(["delta"] * 6 + ["gripper"])
    assert import_robomimic(path, tmp_path / "out", KEYS, control_rate_hz=10, progress=False, choices=kinds)[
        "control_rate_hz"
    ] == 10
    with pytest.raises(ValueError) as err:
        import_robomimic(path, tmp_path / "o2", ["robot0_eef_pos", "robot0_joint_pos"], control_rate_hz=10)
    assert "can.hdf5: data/demo_0/obs has no ['robot0_joint_pos']; its obs keys are ['agentview_image'" in str(
        err.value
    )
    with h5py.File(path, "a") as f:
        f["data/demo_1/actions"][1, 0] = np.inf
    with pytest.raises(ValueError, match=r"data/demo_1: actions holds NaN or inf .* frame 1, value 0"):
        import_robomimic(path, tmp_path / "o3", KEYS, control_rate_hz=10, progress=False)
    with pytest.raises(ValueError, match=r"no mask/test; the file's filters are \['train', 'valid'\]"):
        import_robomimic(path, tmp_path / "o4", KEYS, control_rate_hz=10, filter_key="test", progress=False)


def test_the_import_command_explains_the_mapping(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["import", "lerobot", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "observation.state" in text and "task_index" in text and "fps" in text and "--fewshot-per-task" in text


# ---------------------------------------------------------------------------------------------- POST /adapt


def adapt_upload(server, robot_id: str, filename: str, data: bytes) -> tuple[int, dict]:
    body, ctype = multipart({"robot_id": robot_id}, filename, data)
    return post(server, "/adapt", body, ctype)


def training_npz(tmp_path: Path, lengths: list[int]) -> tuple[bytes, list]:
    from dmil_deploy.data.demos import Demo

    demos = [Demo(*tiny_demo(seed, steps)) for seed, steps in enumerate(lengths)]
    write_task_file(tmp_path / "task.npz", demos)
    return (tmp_path / "task.npz").read_bytes(), demos


def parquet_bytes(table: pa.Table) -> bytes:
    buf = io.BytesIO()
    pq.write_table(table, buf)
    return buf.getvalue()


def lerobot_episodes(*episodes: tuple[np.ndarray, np.ndarray], shuffle: bool = False, **columns) -> pa.Table:
    obs = np.concatenate([o for o, _ in episodes])
    act = np.concatenate([a for _, a in episodes])
    table = pa.table({
        "observation.state": pa.array(obs.tolist(), pa.list_(pa.float32(), 3)),
        "action": pa.array(act.tolist(), pa.list_(pa.float32(), 2)),
        "episode_index": np.concatenate([np.full(len(o), e + 4) for e, (o, _) in enumerate(episodes)]),
        "frame_index": np.concatenate([np.arange(len(o)) for o, _ in episodes]),
        "timestamp": np.concatenate([np.arange(len(o)) / 10 for o, _ in episodes]).astype(np.float32),
        **columns,
    })  # fmt: skip
    return table.take(pa.array(np.random.default_rng(0).permutation(len(obs)))) if shuffle else table


def standard_robomimic(path: Path, lengths: list[int], obs_key: str = "state") -> bytes:
    """A robomimic file with the standard extras around the tiny bundle's one obs key, `state` (3 values)."""
    with h5py.File(path, "w") as f:
        for i, steps in enumerate(lengths):
            obs, act = tiny_demo(i, steps)
            g = f.create_group(f"data/demo_{i}")
            g.attrs["num_samples"] = steps
            g[f"obs/{obs_key}"], g["obs/robot0_eef_pos"], g["next_obs/state"] = obs, obs, obs
            g["actions"], g["states"] = act.astype(np.float64), np.zeros((steps, 9))
            g["rewards"], g["dones"] = np.zeros(steps), np.zeros(steps, np.int64)
        f["data"].attrs["total"] = sum(lengths)
        f["data"].attrs["env_args"] = json.dumps(ENV_ARGS)
        f["mask/train"] = np.array([f"demo_{i}".encode() for i in range(len(lengths))])
    return path.read_bytes()


@pytest.mark.server
def test_adapt_takes_a_training_npz_a_lerobot_parquet_and_a_robomimic_file(tiny_server, tmp_path) -> None:
    data, _ = training_npz(tmp_path, [12, 20])
    status, got = adapt_upload(tiny_server, "imp-npz", "task.npz", data)
    assert status == 200 and got["report"]["demos"] == 2 and got["report"]["demo_steps"] == 32, got
    one = lerobot_episodes(tiny_demo(3, 15))
    status, got = adapt_upload(tiny_server, "imp-pq", "episode_000000.parquet", parquet_bytes(one))
    assert status == 200 and (got["report"]["demos"], got["report"]["demo_steps"]) == (1, 15), got
    two = lerobot_episodes(tiny_demo(3, 15), tiny_demo(4, 11), shuffle=True)
    status, got = adapt_upload(tiny_server, "imp-pq2", "file-000.parquet", parquet_bytes(two))
    assert status == 200 and (got["report"]["demos"], got["report"]["demo_steps"]) == (2, 26), got
    status, got = adapt_upload(tiny_server, "imp-h5", "lift.hdf5", standard_robomimic(tmp_path / "l.hdf5", [9, 14]))
    assert status == 200 and (got["report"]["demos"], got["report"]["demo_steps"]) == (2, 23), got


def bomb_parquet() -> bytes:
    """Under 1 MiB on the wire, but its metadata claims 400k rows of 3 + 2 floats (dictionary-encoded constants)."""
    rows = 400_000
    table = pa.table({
        "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(rows * 3, np.float32)), 3),
        "action": pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(rows * 2, np.float32)), 2),
    })  # fmt: skip
    data = parquet_bytes(table)
    assert len(data) < 500_000
    return data


def malformed_cases(tmp_path: Path) -> dict[str, tuple[str, bytes, int, str, str]]:
    """case: (filename, content, status, code, a word the detail must hold)."""
    _, demos = training_npz(tmp_path, [12, 20])
    obs = np.concatenate([d.observations for d in demos])
    act = np.concatenate([d.actions for d in demos])
    pq_ok = lerobot_episodes(tiny_demo(3, 15))
    return {
        "npz episode_ends not increasing": (
            "t.npz", npz_bytes(observations=obs, actions=act, episode_ends=np.array([20, 12])), 422, "malformed_npz",
            "episode_ends",
        ),
        "npz episode_ends short of the rows": (
            "t.npz", npz_bytes(observations=obs, actions=act, episode_ends=np.array([12, 30])), 422, "malformed_npz",
            "32 rows",
        ),
        "npz episode_ends of floats": (
            "t.npz", npz_bytes(observations=obs, actions=act, episode_ends=np.array([12.0, 32.0])), 422,
            "malformed_npz", "episode_ends",
        ),
        "parquet without an action column": (
            "e.parquet", parquet_bytes(pq_ok.drop_columns(["action"])), 422, "malformed_parquet",
            "no column 'action'; its columns are ['observation.state', 'episode_index'",
        ),
        "parquet not a parquet": ("e.parquet", b"PAR1 but nothing else", 422, "malformed_parquet", "parquet"),
        "parquet with ragged states": (
            "e.parquet",
            parquet_bytes(pq_ok.set_column(0, "observation.state", pa.array([[0.1] * 3] * 14 + [[0.1] * 2]))), 422,
            "malformed_parquet", "ragged",
        ),
        "parquet claiming 400k rows": ("e.parquet", bomb_parquet(), 413, "too_large", "400000 rows"),
        "hdf5 without the model's obs key": (
            "d.hdf5", standard_robomimic(tmp_path / "k.hdf5", [9], obs_key="object"), 422, "malformed_hdf5",
            "its obs keys are ['object', 'robot0_eef_pos'] (the model's obs_keys: ['state'])",
        ),
    }  # fmt: skip


@pytest.mark.server
def test_malformed_uploads_of_the_new_formats_get_a_4xx_naming_the_problem(tiny_server, tmp_path) -> None:
    for case, (filename, data, status, code, word) in malformed_cases(tmp_path).items():
        got_status, got = adapt_upload(tiny_server, "bystander", filename, data)
        assert (got_status, got["error"]) == (status, code) and word in got["detail"], (case, got)
    status, got = adapt_upload(tiny_server, "bystander", "d.csv", b"1,2,3")
    assert status == 415 and ".parquet" in got["detail"], got


def test_a_server_without_pyarrow_answers_415_naming_the_extra(monkeypatch) -> None:
    from dmil_deploy.data.readers import read_upload
    from dmil_deploy.settings import InputError
    from server.uploads import upload_error

    data = parquet_bytes(lerobot_episodes(tiny_demo(3, 15)))
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # `import pyarrow` raises ImportError
    with pytest.raises(InputError) as err:
        read_upload(data, "e.parquet", [("state", 3)], 10**6)
    assert upload_error(err.value).status == 415 and "dmil-deploy[import]" in err.value.detail
