"""Installing where robots are, from a wheel (README, "Installing where robots are"): the package is not on the
registry, so a robot computer installs the wheel that `make wheel` builds, with the extra of its job.

`make wheel` runs on a copy of this checkout's packaging; its one wheel goes into a fresh virtual environment of the
robot's interpreter (Python 3.12, Ubuntu 24.04's, when one is found as tests/test_client_python_versions.py finds
it; else this suite's) as `pip install 'dmil_deploy-...whl[client]'`, offline from the client's wheelhouse. The
installed copy then imports the client without torch, carries the built-in embodiment files and the operator page's
files, no bundles, and its `dmil-router --fleet` lists a real dmil-server on 127.0.0.1."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from server_harness import ServerProcess
from test_client_python_versions import HEAVY, interpreter, pip_env, run, staged_checkout, wheelhouse

pytestmark = pytest.mark.server

REPO = Path(__file__).resolve().parents[1]

PROBE = r"""
import json, sys
import dmil_deploy, dmil_deploy.client, dmil_deploy.protocol
from dmil_deploy.embodiments import BUILTIN, PANDA_ROBOSUITE
heavy = tuple(json.loads(sys.argv[1]))
print(json.dumps({
    "package": dmil_deploy.__file__, "prefix": sys.prefix,
    "loaded": sorted(m for m in sys.modules if m.split(".")[0] in heavy),
    "builtin": str(BUILTIN), "panda": [PANDA_ROBOSUITE.key, PANDA_ROBOSUITE.obs_dim],
}))
"""


def robot_python() -> tuple[str, str]:
    """Ubuntu 24.04's Python (3.12) where one is found, else this suite's; with its version."""
    found = interpreter("3.12")
    if found and Path(found).exists():
        return found, "3.12"
    return sys.executable, f"{sys.version_info[0]}.{sys.version_info[1]}"


@pytest.fixture(scope="module")
def server(tiny_bundle, tmp_path_factory):
    srv = ServerProcess([tiny_bundle], tmp_path_factory.mktemp("wheel") / "s", extra=["--server-id", "wheel-lab"])
    yield srv.wait_ready()
    srv.stop()


def test_the_wheel_of_make_wheel_installs_a_robot_computer(server, tmp_path) -> None:
    python, version = robot_python()
    house = wheelhouse(python, version)  # the client's dependencies and setuptools (the build), offline
    source = staged_checkout(tmp_path / "src")
    shutil.copy2(REPO / "Makefile", source / "Makefile")
    offline = pip_env() | {"PIP_NO_INDEX": "1", "PIP_FIND_LINKS": str(house)}
    run(["make", "-C", str(source), "wheel", f"PYTHON={python}"], 300, env=offline)
    wheels = list((source / "dist").glob("dmil_deploy-*.whl"))
    assert len(wheels) == 1 and wheels[0].name.endswith("-py3-none-any.whl"), wheels  # one wheel for every Python
    names = zipfile.ZipFile(wheels[0]).namelist()
    assert any(n.startswith("dmil_deploy/embodiments/builtin/") and n.endswith(".json") for n in names)
    assert any(n.startswith("server/ui/") for n in names)
    assert not any(n.startswith("bundles/") for n in names)  # bundles travel beside the wheel, not in it

    venv = tmp_path / "venv"
    run([python, "-m", "venv", str(venv)], 120)
    py = str(venv / "bin" / "python")
    run([py, "-m", "pip", "install", "--quiet", f"{wheels[0]}[client]"], 600, env=offline)
    report = json.loads(run([py, "-c", PROBE, json.dumps(HEAVY)], 120, cwd=tmp_path, env=pip_env()).stdout)
    assert Path(report["package"]).is_relative_to(Path(report["prefix"]))  # the installed copy, not the checkout
    assert report["loaded"] == [], f"the client loaded {report['loaded']}"
    assert Path(report["builtin"]).is_relative_to(Path(report["prefix"]))  # the built-in embodiments' files, installed
    assert report["panda"][0].startswith("panda-robosuite/") and report["panda"][1] > 0, report

    fleet = subprocess.run([str(venv / "bin" / "dmil-router"), "--fleet", "--connect", server.zenoh_endpoint],
                           capture_output=True, text=True, timeout=60, cwd=tmp_path, env=pip_env())  # fmt: skip
    assert fleet.returncode == 0 and fleet.stdout.splitlines()[0] == "servers up (1): wheel-lab", fleet
    assert os.access(venv / "bin" / "dmil-sim", os.X_OK)  # every entry point installed
