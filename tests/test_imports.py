"""Import boundaries, each checked in a fresh interpreter: the server never loads the training side or a
simulator, and the robot side (the protocol module, the client, a simulated arm) never loads torch."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from server_harness import TOKEN, ServerProcess

from dmil_deploy.algo.config import make_config
from dmil_deploy.deploy.bundle import initialised_bundle
from dmil_deploy.embodiments import SAWYER_METAWORLD

pytestmark = pytest.mark.server

TRAINING_SIDE = (
    "dmil_deploy.envs",
    "dmil_deploy.train",
    "dmil_deploy.eval",
    "dmil_deploy.envs.collect",
    "metaworld",
    "robosuite",
    "mujoco",
    "gymnasium",
)


def loaded_after(code: str, prefixes: tuple[str, ...]) -> list[str]:
    """Run `code` in a fresh interpreter; the loaded modules whose names start with any of `prefixes`."""
    probe = f"{code}\nimport json, sys\nprint(json.dumps(sorted(m for m in sys.modules if m.startswith({prefixes!r}))))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_server_app_loads_no_training_code_and_no_simulator() -> None:
    assert loaded_after("import server.app", TRAINING_SIDE) == []


def test_the_protocol_module_the_client_and_the_router_load_no_torch() -> None:
    code = "import dmil_deploy.protocol, dmil_deploy.client, dmil_deploy.fleet, dmil_deploy.router"
    assert loaded_after(code, ("torch",)) == []


def test_a_simulated_arm_runs_an_episode_without_torch(tmp_path) -> None:
    pytest.importorskip("metaworld")
    bundle = initialised_bundle(tmp_path / "sawyer", make_config("cpu", hidden=32, depth=2), SAWYER_METAWORLD)
    srv = ServerProcess([str(bundle)], tmp_path / "state").wait_ready()
    try:
        args = ["metaworld", "--task", "reach-v3", "--robot-id", "no-torch", "--episodes", "1", "--max-steps", "30"]
        args += ["--server", srv.url, "--zenoh", srv.zenoh_endpoint, "--out", str(tmp_path / "sim"), "--unpaced"]
        code = f"import os; os.environ['DMIL_TOKEN'] = {TOKEN!r}\nfrom sim_clients.cli import main\nmain({args!r})"
        assert loaded_after(code, ("torch",)) == []
    finally:
        srv.stop()
