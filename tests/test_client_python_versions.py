"""The robot side installs where robots are: `pip install 'dmil-deploy[client]'` on Python 3.11, 3.12 (Ubuntu 24.04,
ROS 2 Jazzy) and 3.13, then drives a real dmil-server from that interpreter.

For each interpreter found (`DMIL_PY311` / `DMIL_PY312` / `DMIL_PY313`, else pyenv's, else `python3.1x` on PATH), a
fresh virtual environment gets this checkout, non-editable, with the `client` extra (numpy and eclipse-zenoh, as a
robot computer would); a script run by that interpreter then imports the protocol module and the client (and checks
that nothing heavier came along: no torch, FastAPI, ...), round-trips an act query and its reply through the protocol
module, and sends act queries over Zenoh on 127.0.0.1 to a real dmil-server (this suite's interpreter) with an
`ActClient` holding the robot's reply key. Its actions must be finite, of the bundle's act_dim, within its bounds, and
the very actions a client of this suite's interpreter gets for the same observations.

The wheels come from the package registry once, into `build/client-pythons/py<version>-<hash>/` (the hash of the
requirements pyproject.toml names for the client; `PIP_CACHE_DIR` is `build/pip-cache`); every later run installs from
there with `--no-index`, offline. An interpreter
that is not found skips its case, except in CI (`CI=true`), where it fails. `DMIL_CLIENT_NUMPY` (a requirement, e.g.
`numpy==1.26.4`) installs another numpy than the newest the range allows: how the range in pyproject.toml was checked.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import shutil
import subprocess
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from server_harness import TOKEN, ServerProcess

from dmil_deploy.client import ActClient, open_session

pytestmark = pytest.mark.server

REPO = Path(__file__).resolve().parents[1]
BUILD = REPO / "build"
PYTHONS = ("3.11", "3.12", "3.13")
ROBOT = "arm-py"
# what a robot computer must not load with the client (the server's and the training side's dependencies)
HEAVY = ("torch", "fastapi", "starlette", "uvicorn", "pydantic", "onnx", "onnxruntime", "safetensors", "h5py",
         "matplotlib", "metaworld", "robosuite", "mujoco", "gymnasium", "tqdm", "multipart", "server")  # fmt: skip
OBSERVATIONS = np.array(
    [[0.0, 0.0, 0.0], [0.9, -0.9, 0.5], [-0.7, 0.3, -0.2], [1e6, -1e6, 3.4e38], [0.1, 0.2, 0.3]], np.float32
)

PROBE = r"""
import json, math, sys
import numpy as np
import dmil_deploy, dmil_deploy.protocol as P, dmil_deploy.client as C

endpoint, url, token, robot = sys.argv[1:5]
observations = json.loads(sys.argv[5])
heavy = tuple(json.loads(sys.argv[6]))
loaded = sorted(m for m in sys.modules if m.split(".")[0] in heavy)

# the wire format, offline: an act query and its reply, encoded and decoded with the protocol module
obs = np.asarray([0.5, -1.25, 3.0e38], np.float32)
raw = P.encode_floats(obs)
assert raw == obs.astype("<f4").tobytes() and len(raw) == 12
back = P.decode_floats(raw, 3)
assert back.dtype == np.dtype("<f4") and back.tolist() == obs.tolist(), back
assert P.decode_floats(raw, 4) is None and P.decode_floats(raw[:-1], 3) is None
key, nonce = P.new_reply_key(), "0123456789abcdef"
qmac = P.query_mac(key, "act-query", robot, nonce, 7, raw)
query = P.parse_attachment(P.query_attachment(7, nonce, qmac, budget_us=20000.0))
assert query["seq"] == 7 and query["nonce"] == nonce and query["budget_us"] == 20000.0, query
assert P.verify(query["mac"], key, "act-query", robot, nonce, 7, raw)
assert not P.verify(query["mac"], key, "act-query", robot, nonce, 8, raw)
action = P.encode_floats(np.float32([0.25, -0.5]))
rmac = P.act_reply_mac(key, robot, nonce, 7, 2, int(np.int64(1)), False, action)
reply_raw = P.reply_attachment(7, 2, int(np.int64(1)), np.float32(12.5), np.bool_(False), rmac)
reply = P.parse_attachment(reply_raw)
expected = {"seq": 7, "version": 2, "skill": 1, "compute_us": 12.5, "stopped": False, "mac": rmac}
assert reply == expected and reply_raw == json.dumps(expected).encode(), reply_raw
assert P.verify(reply["mac"], key, "act-reply", robot, nonce, 7, 2, 1, False, action)
assert P.decode_floats(action, 2).tolist() == [0.25, -0.5]
assert P.error_reason(P.error_payload("bad_size", "x")) == "error:bad_size"
assert P.error_reason(b"Timeout") == "timeout"
spec = {"hold_action": [0.0, 0.0, -1.0], "channels": {"motion": [0, 1], "gripper": [2]}}
assert P.hold_action(spec, np.float32([0.3, 0.4, 1.0])).tolist() == [0.0, 0.0, 1.0]
for bad in (b"[1]", b'{"seq": NaN}', b"{" * 9 + b"}" * 9):
    try:
        P.parse_attachment(bad)
    except ValueError:
        continue
    raise AssertionError(f"{bad!r} was accepted")

# a real server over Zenoh, as a robot: its reply key from PUT, then signed act queries
key = C.ServerClient(url, token).register(robot)["reply_key"]
session = C.open_session([endpoint])
client = C.ActClient(session, robot, timeout=2.0, reply_key=key)
results = [client.act(np.asarray(o, np.float32)) for o in observations]
client.close()
session.close()
print(json.dumps({
    "python": list(sys.version_info[:3]), "numpy": np.__version__, "package": dmil_deploy.__file__,
    "prefix": sys.prefix, "loaded": loaded, "act_dim": client.act_dim, "spec_bounds": client.spec["act_bounds"],
    "fresh": [r.fresh for r in results], "reasons": [r.reason for r in results],
    "actions": [r.action.astype(float).tolist() for r in results], "forged": client.stats.forged,
}))
"""


def interpreter(version: str) -> str | None:
    """The interpreter of a Python version: $DMIL_PY3xx, else pyenv's newest of that version, else python3.x."""
    named = os.environ.get(f"DMIL_PY{version.replace('.', '')}")
    if named:
        return named
    pyenv = Path(os.environ.get("PYENV_ROOT", Path.home() / ".pyenv")) / "versions"
    found = sorted(glob.glob(str(pyenv / f"{version}.*" / "bin" / f"python{version}")), key=version_key)
    return found[-1] if found else shutil.which(f"python{version}")


def version_key(path: str) -> tuple[int, ...]:
    patch = Path(path).parents[1].name.split(".")[2]
    return (int(patch),) if patch.isdigit() else (-1,)


def requirements() -> list[str]:
    """What a robot computer installs with the client, and what the package builds with (pyproject.toml)."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    reqs = project["project"]["dependencies"] + project["project"]["optional-dependencies"]["client"]
    return reqs + project["build-system"]["requires"] + [os.environ.get("DMIL_CLIENT_NUMPY", "")]


def run(args: list[str], timeout: float, **kw) -> subprocess.CompletedProcess:
    out = subprocess.run(args, capture_output=True, text=True, timeout=timeout, **kw)
    assert out.returncode == 0, f"{' '.join(args)}\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out


def pip_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    return env | {"PIP_CACHE_DIR": str(BUILD / "pip-cache"), "PIP_DISABLE_PIP_VERSION_CHECK": "1"}


def wheelhouse(python: str, version: str) -> Path:
    """The client's wheels for this interpreter, from the registry the first time; keyed on what pyproject.toml asks
    for (an edit elsewhere in it keeps them), so that a rerun installs offline."""
    reqs = [r for r in requirements() if r]
    digest = hashlib.sha256(json.dumps(reqs).encode()).hexdigest()[:12]
    house = BUILD / "client-pythons" / f"py{version}-{digest}"
    if not (house / "complete").is_file():
        for stale in house.parent.glob(f"py{version}-*"):  # wheels for other requirements
            shutil.rmtree(stale, ignore_errors=True)
        download = [python, "-m", "pip", "download", "--quiet", "--only-binary=:all:", "--dest", str(house)]
        run([*download, *reqs], 600, env=pip_env())
        (house / "complete").write_text("\n".join(reqs) + "\n")
    return house


def staged_checkout(dest: Path) -> Path:
    """This checkout's packaging and packages, copied (a non-editable build writes into its source tree)."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    dest.mkdir(parents=True)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, dest / name)
    for package in ("dmil_deploy", "server", "sim_clients"):
        shutil.copytree(REPO / package, dest / package, ignore=ignore)
    return dest


@pytest.fixture(scope="module")
def server(tiny_bundle, tmp_path_factory):
    srv = ServerProcess([tiny_bundle], tmp_path_factory.mktemp("py-versions") / "s").wait_ready()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def expected(server) -> np.ndarray:
    """The actions a client of this suite's interpreter gets for OBSERVATIONS."""
    key = server.client.register(ROBOT)["reply_key"]
    session = open_session([server.zenoh_endpoint])
    client = ActClient(session, ROBOT, timeout=2.0, reply_key=key)
    results = [client.act(o) for o in OBSERVATIONS]
    client.close()
    session.close()
    assert all(r.fresh for r in results), [r.reason for r in results]
    return np.stack([r.action for r in results])


@pytest.mark.parametrize("version", PYTHONS)
def test_the_client_installs_and_drives_a_server_on(version, server, expected, tmp_path) -> None:
    python = interpreter(version)
    if python is None or not Path(python).exists():
        message = (
            f"no Python {version} interpreter (set DMIL_PY{version.replace('.', '')}, or install it with pyenv: "
            f"pyenv install {version})"
        )
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    start = time.monotonic()
    house = wheelhouse(python, version)
    fetched = time.monotonic()
    venv = tmp_path / "venv"
    run([python, "-m", "venv", str(venv)], 120)
    py = str(venv / "bin" / "python")
    source = staged_checkout(tmp_path / "src")
    pins = [r for r in [os.environ.get("DMIL_CLIENT_NUMPY", "")] if r]
    install = [py, "-m", "pip", "install", "--quiet", "--no-index", "--find-links", str(house), f"{source}[client]"]
    run([*install, *pins], 600, env=pip_env())
    installed = time.monotonic()
    args = [py, "-c", PROBE, server.zenoh_endpoint, server.url, TOKEN, ROBOT]
    out = run([*args, json.dumps(OBSERVATIONS.tolist()), json.dumps(HEAVY)], 120, cwd=tmp_path, env=pip_env())
    report = json.loads(out.stdout.strip().splitlines()[-1])
    print(
        f"Python {version}: numpy {report['numpy']}; wheels {fetched - start:.1f} s, venv and install "
        f"{installed - fetched:.1f} s, probe {time.monotonic() - installed:.1f} s"
    )

    assert report["python"][:2] == [int(v) for v in version.split(".")]
    assert Path(report["package"]).is_relative_to(Path(report["prefix"]))  # the installed copy, not the checkout
    assert report["loaded"] == [], f"the client loaded {report['loaded']}"
    assert report["fresh"] == [True] * len(OBSERVATIONS), report["reasons"]
    assert report["forged"] == 0
    actions = np.asarray(report["actions"], np.float32)
    assert actions.shape == (len(OBSERVATIONS), report["act_dim"]) == expected.shape
    assert np.isfinite(actions).all()
    low, high = (np.asarray(report["spec_bounds"][k], np.float32) for k in ("low", "high"))
    assert (actions >= low).all() and (actions <= high).all()
    np.testing.assert_array_equal(actions, expected)
