"""Bring your own robot, end to end: a made-up robot defined only by its embodiment file (the synthetic point-mass
family, under a name of its own), its demonstrations written as a LeRobot dataset and as a robomimic file by those
formats' own libraries, imported with `dmil import`, meta-trained, exported, served by a real dmil-server given the
file, adapted from one imported episode, and driven through the loop of docs/robot-integration.md, executed as it is
written, with a simulated arm standing in for the hardware."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from server_harness import TOKEN, ServerProcess, repo_env

from dmil_deploy.client import HTTPError
from dmil_deploy.data.format import read_manifest, read_task_file
from dmil_deploy.deploy.bundle import load_bundle
from dmil_deploy.envs import synthetic

pytestmark = [pytest.mark.server]
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
h5py = pytest.importorskip("h5py")

ROOT = Path(__file__).resolve().parents[1]
RATE_HZ = 50
EMBODIMENT = {
    "format": "dmil-embodiment/1",
    "name": "test-point-arm",
    "version": 1,
    "about": "the synthetic point mass as a user's robot: a 2-d position, a 2-d displacement command",
    "observation": [{"key": "pos", "dim": 2, "least_std": 0.01}],
    "actions": [{"name": "dx", "kind": "delta"}, {"name": "dy", "kind": "delta"}],
    "gripper_channels": [],
    "hold_action": [0.0, 0.0],
}


def dmil(*args: str, returncode: int = 0) -> subprocess.CompletedProcess:
    out = subprocess.run([sys.executable, "-m", "dmil_deploy.cli", *args], capture_output=True, text=True,
                         env=repo_env(), timeout=300)  # fmt: skip
    assert out.returncode == returncode, out.stderr
    return out


def write_lerobot(root: Path, tasks: dict[str, list]) -> list[Path]:
    """A LeRobotDataset v2.1 on disk: meta/info.json, meta/tasks.jsonl, one parquet file per episode."""
    (root / "meta").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    names = sorted(tasks)
    info = {"codebase_version": "v2.1", "fps": RATE_HZ, "robot_type": "test-point-arm", "total_tasks": len(names),
            "features": {"observation.state": {"dtype": "float32", "shape": [2]},
                         "action": {"dtype": "float32", "shape": [2]}}}  # fmt: skip
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                       for i, t in enumerate(names)))  # fmt: skip
    files, episode, index = [], 0, 0
    for task_index, name in enumerate(names):
        for demo in tasks[name]:
            n = len(demo)
            table = pa.table({
                "observation.state": pa.array(demo.observations.tolist(), pa.list_(pa.float32(), 2)),
                "action": pa.array(demo.actions.tolist(), pa.list_(pa.float32(), 2)),
                "timestamp": pa.array(np.arange(n) / RATE_HZ, pa.float32()),
                "frame_index": pa.array(np.arange(n), pa.int64()),
                "episode_index": pa.array(np.full(n, episode), pa.int64()),
                "index": pa.array(np.arange(index, index + n), pa.int64()),
                "task_index": pa.array(np.full(n, task_index), pa.int64()),
            })  # fmt: skip
            files.append(root / "data" / "chunk-000" / f"episode_{episode:06d}.parquet")
            pq.write_table(table, files[-1])
            episode, index = episode + 1, index + n
    return files


def write_robomimic(path: Path, demos: list, key: str = "pos") -> None:
    """robomimic's layout, with the members a real file has beside the ones read (the position as obs/<key>)."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "PointArm", "env_kwargs": {"control_freq": RATE_HZ}})
        for i, demo in enumerate(demos):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = len(demo)
            g.create_dataset(f"obs/{key}", data=demo.observations)
            g.create_dataset("actions", data=demo.actions)
            g.create_dataset("states", data=np.zeros((len(demo), 5)))
            g.create_dataset("rewards", data=np.zeros(len(demo)))
            g.create_dataset("dones", data=np.zeros(len(demo)))
        f.create_dataset("mask/train", data=np.array([f"demo_{i}".encode() for i in range(len(demos))]))


class PointArm:
    """The stand-in for the hardware: a point mass the loop reads and commands, teleoperated by the family's
    scripted expert for the demonstration."""

    def __init__(self, task: synthetic.PointTask) -> None:
        self.task, self.pos, self.sent = task, np.zeros(2), []

    def read_sensors(self) -> dict[str, np.ndarray]:
        return {"pos": self.pos.copy()}

    def teleop_command(self) -> np.ndarray:
        return synthetic.skill_action(synthetic.expert_skill(self.task, self.pos), self.pos)

    def send(self, action: np.ndarray) -> None:
        action = np.asarray(action, np.float64)
        assert action.shape == (2,) and np.isfinite(action).all()
        self.sent.append(action)
        self.pos = self.pos + action


def documented_loop() -> dict:
    """The robot_loop.py block of docs/robot-integration.md, executed as written."""
    text = (ROOT / "docs" / "robot-integration.md").read_text()
    blocks = re.findall(r"```python\n(# robot_loop\.py.*?)```", text, re.S)
    assert len(blocks) == 1, "docs/robot-integration.md must hold one robot_loop.py block"
    namespace: dict = {"__name__": "robot_loop"}
    exec(compile(blocks[0], "docs/robot-integration.md:robot_loop.py", "exec"), namespace)
    return namespace


@pytest.fixture(scope="module")
def imported(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("own-robot")
    (root / "point-arm.json").write_text(json.dumps(EMBODIMENT))
    tasks = synthetic.make_dataset(synthetic.train_tasks()[:4], 6, seed=0)
    episodes = write_lerobot(root / "lerobot", tasks)
    first = sorted(tasks)[0]
    write_robomimic(root / "demos.hdf5", tasks[first])
    dmil("import", "lerobot", str(root / "lerobot"), "--out", str(root / "data"), "--fewshot-per-task", "2",
         "--embodiment", str(root / "point-arm.json"))  # fmt: skip
    dmil("import", "robomimic", str(root / "demos.hdf5"), "--out", str(root / "data-rm"), "--obs-keys", "pos",
         "--task", first, "--action-kinds", "delta")  # fmt: skip
    return {"root": root, "tasks": tasks, "episodes": episodes, "first": first}


def test_both_formats_import_what_was_written(imported) -> None:
    root, tasks, first = imported["root"], imported["tasks"], imported["first"]
    manifest = read_manifest(root / "data")
    assert manifest["obs_dim"] == 2 and manifest["act_dim"] == 2 and manifest["control_rate_hz"] == RATE_HZ
    assert len(manifest["split"]["train"]) == len(tasks)
    file_of = {entry["task"]: name for name, entry in manifest["tasks"].items()}  # task string -> file name
    assert sorted(file_of) == sorted(tasks) and sorted(file_of.values()) == manifest["split"]["train"]
    lerobot_first = read_task_file(root / "data" / "train" / f"{file_of[first]}.npz")
    robomimic_first = read_task_file(root / "data-rm" / "train" / f"{file_of[first]}.npz")
    assert len(lerobot_first) == 4 and len(robomimic_first) == 6  # two of LeRobot's six kept for few-shot
    for a, b, source in zip(lerobot_first, robomimic_first, tasks[first], strict=False):
        assert np.array_equal(a.observations, source.observations) and np.array_equal(a.actions, source.actions)
        assert np.array_equal(b.observations, source.observations) and np.array_equal(b.actions, source.actions)


def test_own_robot_trains_exports_serves_adapts_and_drives(imported, tmp_path) -> None:
    root = imported["root"]
    embodiment_file = root / "point-arm.json"
    dmil("train", "--data", str(root / "data"), "--out", str(tmp_path / "run"), "--preset", "synthetic",
         "--steps", "30", "--hidden", "16", "--depth", "1", "--tasks-per-step", "2")  # fmt: skip
    dmil("export", str(tmp_path / "run"), "--out", str(tmp_path / "bundle"))  # the embodiment the data recorded
    bundle = load_bundle(tmp_path / "bundle")
    assert bundle.spec["embodiment"] == "test-point-arm/1" and bundle.spec["obs_keys"] == [{"key": "pos", "dim": 2}]
    assert (bundle.normalizer.obs_std >= 0.01 - 1e-7).all() and bundle.spec["control_rate_hz"] == RATE_HZ
    run, data = str(tmp_path / "run"), str(root / "data")
    held = dmil("heldout", run, "--data", data, "--splits", "train", "--shots", "0", "1", "--draws", "1",
                "--out", str(tmp_path / "heldout.json"))  # fmt: skip
    assert "train/1-shot" in held.stdout and json.loads((tmp_path / "heldout.json").read_text())["summary"]
    no_sim = dmil("evaluate", run, "--data", data, "--splits", "train", "--out", str(tmp_path / "e.json"), returncode=2)
    assert "names none" in no_sim.stderr and "dmil heldout" in no_sim.stderr
    no_tasks = dmil("plot", "--skills", run, "--data", data, "--out", str(tmp_path / "s.png"), returncode=2)
    assert "name the tasks with --tasks" in no_tasks.stderr
    task = read_manifest(root / "data")["split"]["train"][0]
    dmil("plot", "--skills", run, "--data", data, "--tasks", task, "--out", str(tmp_path / "skills.png"))
    assert (tmp_path / "skills.png").stat().st_size > 1000

    srv = ServerProcess([str(tmp_path / "bundle")], tmp_path / "state",
                        extra=["--embodiment", str(embodiment_file)]).wait_ready()  # fmt: skip
    try:
        episode = imported["episodes"][5]  # the first task's last episode: kept out of training (few-shot)
        first = srv.client.adapt_file("arm-1", str(episode))
        assert first["version"] == 1 and first["report"]["demos"] == 1
        if shutil.which("curl"):  # the doc's curl line, against this server
            curl = re.search(r"(curl -sS .*?/adapt)\n", (ROOT / "docs" / "robot-integration.md").read_text(), re.S)[1]
            curl = (curl.replace("$(cat /etc/dmil/token)", TOKEN).replace("http://policy-pc:8000", srv.url)
                    .replace("robot_id=ur5e-1", "robot_id=arm-2").replace("@demo.npz", f"@{tmp_path / 'curl.npz'}")
                    .replace("\\\n", " "))  # fmt: skip
            demo = imported["tasks"][imported["first"]][0]
            np.savez(tmp_path / "curl.npz", observations=demo.observations, actions=demo.actions)
            answer = json.loads(subprocess.run(["bash", "-c", curl], capture_output=True, text=True, check=True).stdout)
            assert answer["version"] == 1 and answer["robot_id"] == "arm-2"

        loop = documented_loop()
        arm = PointArm(synthetic.test_tasks()[0])
        steps = 60
        report = loop["run"](arm, srv.url, srv.zenoh_endpoint, TOKEN, "arm-1", embodiment_file,
                             demo_steps=synthetic.LENGTH, steps=steps, workdir=tmp_path)  # fmt: skip
        assert report["version"] == 2  # the recorded demonstration, on top of the imported one
        driven = report["driven"]
        assert driven["fresh"] + driven["held"] == steps and driven["fresh"] >= steps - max(2, steps // 20)
        assert driven["stopped"] == 0 and set(driven["skills"]) <= set(range(bundle.spec["num_skills"]))
        assert report["while_stopped"]["stopped"] + report["while_stopped"]["held"] == 5
        assert report["while_stopped"]["stopped"] >= 3 and report["after_rollback"] == 0
        motion = np.array(arm.sent[synthetic.LENGTH : synthetic.LENGTH + steps])
        assert np.abs(motion).max() > 0 and (np.abs(motion) <= np.abs(bundle.act_high).max() + 1e-6).all()
        held = np.array(arm.sent[synthetic.LENGTH + steps :])
        assert len(held) == 5 and (held[np.abs(held).sum(1) > 0].size == 0)  # stopped: the hold action, zero motion
    finally:
        srv.stop()


# ---------------------------------------------------------------------------------------- an absolute-position arm

ABSOLUTE = {
    **EMBODIMENT,
    "name": "test-point-arm-absolute",
    "about": "the point arm commanding absolute position targets (as an SO-100 commands joint targets); its "
    "recorder writes the position as 'arm_xy'",
    "observation": [{"key": "pos", "dim": 2, "least_std": 0.01, "source_key": "arm_xy"}],
    "actions": [
        {"name": "x", "kind": "absolute", "reading": "pos[0]"},
        {"name": "y", "kind": "absolute", "reading": "pos[1]"},
    ],
    "hold_action": [None, None],
}
DELTA = 0.05  # the server's --max-action-delta: on an absolute channel, the step from the last target applied


class AbsolutePointArm(PointArm):
    """The point arm whose controller moves to each target it is sent: zero is a jump to the origin."""

    def __init__(self, task: synthetic.PointTask, start: np.ndarray) -> None:
        super().__init__(task)
        self.pos = np.asarray(start, np.float64)

    def teleop_command(self) -> np.ndarray:
        return self.pos + super().teleop_command()

    def send(self, action: np.ndarray) -> None:
        action = np.asarray(action, np.float64)
        assert action.shape == (2,) and np.isfinite(action).all()
        self.sent.append((self.pos.copy(), action))
        self.pos = action


def held_where_it_was(arm: AbsolutePointArm, since: int) -> None:
    """Every action sent from `since` on held the arm where it was, to float32 precision, and none is zero."""
    for before, action in arm.sent[since:]:
        np.testing.assert_allclose(action, before, rtol=0, atol=1e-6)
        assert np.abs(action).min() > 0.1  # the arm starts away from the origin, which is where a zero would send it


def test_an_absolute_position_arm_is_held_where_it_is_on_a_stop_a_timeout_and_a_dropped_reply(tmp_path) -> None:
    """The documented loop drives an arm whose actions are absolute targets: a stop before the first act, a stop
    after it, a client timeout and a server that no longer answers each hold it where it is, never at zero; and
    --max-action-delta limits each step from the last target applied (the first from where the arm stands)."""
    emb_file = tmp_path / "abs-arm.json"
    emb_file.write_text(json.dumps(ABSOLUTE))
    tasks = synthetic.make_dataset(synthetic.train_tasks()[:4], 4, seed=1)
    absolute = {name: [type(d)(d.observations, d.observations + d.actions, d.info) for d in demos]
                for name, demos in tasks.items()}  # fmt: skip
    episodes = write_lerobot(tmp_path / "lerobot", absolute)
    dmil("import", "lerobot", str(tmp_path / "lerobot"), "--out", str(tmp_path / "data"), "--fewshot-per-task", "1",
         "--embodiment", str(emb_file))  # fmt: skip
    assert read_manifest(tmp_path / "data")["action_kinds"] == ["absolute", "absolute"]
    dmil("train", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "run"), "--preset", "synthetic",
         "--steps", "10", "--hidden", "16", "--depth", "1", "--tasks-per-step", "2")  # fmt: skip
    dmil("export", str(tmp_path / "run"), "--out", str(tmp_path / "bundle"))
    spec = load_bundle(tmp_path / "bundle").spec
    assert spec["channels"]["readings"] == [0, 1]
    assert spec["obs_keys"] == [{"key": "pos", "dim": 2, "source_key": "arm_xy"}]
    limits = ["--embodiment", str(emb_file), "--max-action-delta", str(DELTA)]
    srv = ServerProcess([str(tmp_path / "bundle")], tmp_path / "state", extra=limits).wait_ready()
    loop = documented_loop()
    arm = AbsolutePointArm(synthetic.test_tasks()[0], start=[0.45, -0.35])
    embodiment = json.loads(emb_file.read_text())
    try:
        srv.client.register("abs-1")
        srv.client.stop("abs-1")  # stopped before the robot's first act: the server holds it at its own reading
        http, session, client, _, adapted = loop["connect"](srv.url, srv.zenoh_endpoint, TOKEN, "abs-1", emb_file,
                                                            episodes[-1])  # fmt: skip
        try:
            assert adapted["version"] == 1
            assert loop["drive"](arm, client, embodiment, 3)["stopped"] == 3
            held_where_it_was(arm, 0)
            http.resume("abs-1")
            driven = loop["drive"](arm, client, embodiment, 20)
            assert driven["fresh"] >= 15
            steps = np.array([action - before for before, action in arm.sent[3:]])
            assert np.abs(steps).max() <= DELTA + 1e-6  # each step from the last target applied, the first included
            moved = len(arm.sent)
            http.stop("abs-1")  # stopped after acting: held at the last target applied
            assert loop["drive"](arm, client, embodiment, 3)["stopped"] == 3
            held_where_it_was(arm, moved)
            http.resume("abs-1")
            impatient = type(client)(session, "abs-1", reply_key=adapted["reply_key"], timeout=1e-6)  # no reply in time
            try:
                timed_out = len(arm.sent)
                counts = loop["drive"](arm, impatient, embodiment, 3)
                assert counts["held"] == 3 and impatient.stats.misses["timeout"] == 3
                held_where_it_was(arm, timed_out)  # a client that never had an action holds at the reading
            finally:
                impatient.close()
            # an upload holds the slot under its source_key (the recorder's name), not under the slot's key
            write_robomimic(tmp_path / "recorded.hdf5", absolute[sorted(absolute)[0]][:1], key="arm_xy")
            assert http.adapt_file("abs-1", str(tmp_path / "recorded.hdf5"))["version"] == 2
            write_robomimic(tmp_path / "by-slot-key.hdf5", absolute[sorted(absolute)[0]][:1], key="pos")
            with pytest.raises(HTTPError, match="arm_xy") as refused:
                http.adapt_file("abs-1", str(tmp_path / "by-slot-key.hdf5"))
            assert 400 <= refused.value.status < 500 and http.robot("abs-1")["version"] == 2
            http.delete("abs-1")  # the server answers no more: a dropped reply
            dropped = len(arm.sent)
            with pytest.raises(RuntimeError, match="act queries in a row missed"):
                loop["drive"](arm, client, embodiment, 12)
            held_where_it_was(arm, dropped)  # the misses, and the loop's own last hold before it stops the arm
            assert len(arm.sent) == dropped + 11
        finally:
            client.close()
            session.close()
    finally:
        srv.stop()
