"""A robot whose state files are damaged (truncated, garbage, missing, NaN weights, links outside the state
directory) is set aside at start-up with the reason, and every other robot is served as it was."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from safetensors.torch import load_file, save_file
from server_harness import ServerProcess, act_err, post, raw_act
from serving import (
    ACROSS_RESTART,
    JSON,
    ML45,
    PANDA,
    adapt_body,
    assert_unchanged,
    snapshot,
)  # fmt: skip

from dmil_deploy.client import open_session

pytestmark = [pytest.mark.server, pytest.mark.sim]


def corrupt_state(robots: Path) -> dict[str, str]:
    """Copies of the good robot, each broken one way; returns robot id -> a word its failure reason contains."""

    def copy(name: str, meta_edit=None) -> Path:
        d = robots / name
        shutil.copytree(robots / "good", d)
        meta = json.loads((d / "robot.json").read_text())
        meta["robot_id"] = name
        if meta_edit:
            meta_edit(meta)
        (d / "robot.json").write_text(json.dumps(meta))
        return d

    copy("truncated").joinpath("v1.safetensors").write_bytes((robots / "good" / "v1.safetensors").read_bytes()[:300])
    copy("garbage").joinpath("robot.json").write_bytes(b"\x00{garbage")
    copy("empty").joinpath("robot.json").write_bytes(b"")
    copy("empty-object").joinpath("robot.json").write_text("{}")
    copy("missing-version", lambda m: (m.update(version=2), m["history"].append({**m["history"][0], "version": 2})))
    (copy("weights-deleted") / "v1.safetensors").unlink()
    shutil.copy(Path(PANDA) / "weights.safetensors", copy("other-model") / "v1.safetensors")
    nan = copy("nan-weights")
    tensors = load_file(str(nan / "v1.safetensors"))
    next(iter(tensors.values()))[0] = float("nan")
    save_file(tensors, str(nan / "v1.safetensors"))
    copy("escape", lambda m: m.update(robot_id="../../escape"))
    outside = robots.parent.parent / "outside"
    shutil.copytree(robots / "good", outside)
    (robots / "linked").symlink_to(outside, target_is_directory=True)
    return {
        "truncated": "v1.safetensors",
        "garbage": "not valid JSON",
        "empty": "not valid JSON",
        "empty-object": "robot.json names robot None",
        "missing-version": "missing",
        "weights-deleted": "missing",
        "other-model": "cannot be served with model",
        "nan-weights": "NaN",
        "escape": "../../escape",
        "linked": "outside the state directory",
    }


def test_a_robot_with_bad_state_is_set_aside_and_every_other_robot_is_served(mw_demo, tmp_path) -> None:
    (tmp_path / "state").mkdir()
    state = tmp_path / "state" / "s"
    srv = ServerProcess([ML45], state).wait_ready()
    probe = mw_demo.observations[20]
    try:
        srv.client.adapt("good", [mw_demo])
        s = open_session([srv.zenoh_endpoint])
        good = snapshot(s, "good", probe)
        s.close()
    finally:
        srv.stop()
    broken = corrupt_state(state / "robots")
    srv = ServerProcess([ML45], state).wait_ready()
    try:
        robots = {r["robot_id"]: r for r in srv.client.robots()}
        assert robots["good"]["state"] == "serving" and robots["good"]["version"] == 1
        s = open_session([srv.zenoh_endpoint])
        assert_unchanged(s, "good", probe, good, ACROSS_RESTART)
        for robot_id, reason in broken.items():
            assert robots[robot_id]["state"] == "failed" and reason in robots[robot_id]["reason"], robots[robot_id]
            assert srv.client.robot(robot_id)["state"] == "failed"
            assert act_err(s, robot_id, probe.astype("<f4").tobytes())["error"] == "robot_failed"
            status, got = post(srv, f"/robots/{robot_id}", b"", None, method="PUT")
            assert (status, got["error"]) == (409, "robot_failed")
            status, got = post(srv, "/adapt", adapt_body(robot_id, mw_demo.observations, mw_demo.actions), JSON)
            assert (status, got["error"]) == (409, "robot_failed")
        assert "set aside" in srv.output()
        for robot_id in ("truncated", "escape", "linked"):
            assert srv.client.delete(robot_id) == {"deleted": robot_id}
            assert raw_act(s, robot_id, probe.astype("<f4").tobytes()) == []
        assert (state.parent / "outside" / "robot.json").is_file()  # the link was removed, not its target
        s.close()
        srv.restart()
        robots = {r["robot_id"]: r for r in srv.client.robots()}
        assert set(robots) == {"good"} | set(broken) - {"truncated", "escape", "linked"}
        s = open_session([srv.zenoh_endpoint])
        assert_unchanged(s, "good", probe, good, ACROSS_RESTART)
        s.close()
    finally:
        srv.stop()
