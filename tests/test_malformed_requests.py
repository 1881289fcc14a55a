"""Malformed requests (JSON bodies, .npz and .hdf5 uploads) get a 4xx with {error, detail}, never a 500, and the
OpenAPI document describes every body."""

from __future__ import annotations

import io
import json
import zipfile

import h5py
import numpy as np
import pytest
from server_harness import http, multipart, npz_bytes, post
from serving import (
    JSON,
    assert_unchanged,
    snapshot,
    tiny_demo,
)  # fmt: skip

from dmil_deploy.client import open_session

pytestmark = [pytest.mark.server, pytest.mark.sim]


def npz_member(name: str, data: bytes) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr(name, data)
    return buf.getvalue()


def lying_npy() -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": (10**10, 39)})
    return buf.getvalue() + bytes(64)


def hdf5(build) -> bytes:
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        build(f)
    return buf.getvalue()


def h5_demo(f, obs=None, act=None) -> None:
    g = f.create_group("data/demo_0")
    g["actions"] = np.zeros((10, 2), np.float32) if act is None else act
    g["obs/state"] = np.zeros((10, 3), np.float32) if obs is None else obs


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def adapt_json(**fields) -> bytes:
    obs, act = tiny_demo(5)
    demo = {"observations": obs.tolist(), "actions": act.tolist()}
    return json.dumps({"robot_id": "e1", "demonstrations": [demo], **fields}).encode()


DIGITS = "7" * 5000
BIG_INT = b'{"robot_id": "e1", "x": ' + DIGITS.encode() + b"}"
BIG_STEPS = b'{"robot_id": "e1", "settings": {"steps": ' + DIGITS.encode() + b"}}"
E_JSON = {  # case: (method, path, body, status, code)
    "model {} in PUT": ("PUT", "/robots/e1", b'{"model": {}}', 422, "bad_request"),
    "model [] in PUT": ("PUT", "/robots/e1", b'{"model": []}', 422, "bad_request"),
    "model {} in /adapt": ("POST", "/adapt", adapt_json(model={}), 422, "bad_request"),
    "model [] in /adapt": ("POST", "/adapt", adapt_json(model=[]), 422, "bad_request"),
    "5000-digit integer": ("POST", "/adapt", BIG_INT, 422, "bad_json"),
    "5000-digit steps": ("POST", "/adapt", BIG_STEPS, 422, "bad_json"),
    "deep nesting": ("POST", "/adapt", b"[" * 100000, 422, "bad_json"),
    "deep nesting in PUT": ("PUT", "/robots/e1", b"[" * 100000, 422, "bad_json"),
    "unknown route": ("GET", "/nowhere", None, 404, "not_found"),
    "wrong method": ("DELETE", "/adapt", None, 405, "method_not_allowed"),
    "rollback with a text version": ("POST", "/robots/bystander/rollback", b'{"version": "one"}', 422, "bad_request"),
}
ZEROS_OBS, ZEROS_ACT = np.zeros((5, 3), np.float32), np.zeros((5, 2), np.float32)
E_FILES = {  # case: (filename, content, status, code)
    "npz header claims 1e10 rows": ("d.npz", npz_member("observations.npy", lying_npy()), 422, "malformed_npz"),
    "npz key observations_²": (
        "d.npz", npz_bytes(**{"observations_²": ZEROS_OBS, "actions_²": ZEROS_ACT}), 422, "malformed_npz"
    ),
    "npz key of 5000 digits": (
        "d.npz", npz_bytes(**{f"observations_{DIGITS}": ZEROS_OBS, f"actions_{DIGITS}": ZEROS_ACT}), 422,
        "malformed_npz",
    ),
    "npz member not a .npy": ("d.npz", npz_member("observations.npy", b"hello, not numpy"), 422, "malformed_npz"),
    "plain .npy named .npz": ("d.npz", npy_bytes(ZEROS_OBS), 422, "malformed_npz"),
    "hdf5 rows differ": ("d.hdf5", hdf5(lambda f: h5_demo(f, act=np.zeros((9, 2), np.float32))), 422, "malformed_hdf5"),
    "hdf5 data a dataset": ("d.hdf5", hdf5(lambda f: f.create_dataset("data", data=np.ones(3))), 422, "malformed_hdf5"),
    "hdf5 demo a dataset": (
        "d.hdf5", hdf5(lambda f: f.create_dataset("data/demo_0", data=np.zeros(3))), 422, "malformed_hdf5"
    ),
    "hdf5 scalar actions": ("d.hdf5", hdf5(lambda f: h5_demo(f, act=np.float32(1.0))), 422, "malformed_hdf5"),
    "hdf5 string observations": ("d.hdf5", hdf5(lambda f: h5_demo(f, obs=np.array([b"a"] * 10))), 422, "bad_dtype"),
    "hdf5 actions a group": (
        "d.hdf5",
        hdf5(lambda f: (f.create_group("data/demo_0/actions"), f.create_group("data/demo_0/obs"))),
        422,
        "malformed_hdf5",
    ),
    "settings nested deeply": ("d.npz", npz_bytes(observations=ZEROS_OBS, actions=ZEROS_ACT), 422, "bad_json"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(E_JSON))
def test_malformed_json_bodies_get_a_4xx_with_error_and_detail(tiny_server, case) -> None:
    method, path, body, status, code = E_JSON[case]
    session = open_session([tiny_server.zenoh_endpoint])
    before = snapshot(session, "bystander", np.zeros(3, np.float32))
    got_status, got = post(tiny_server, path, body, JSON if body else None, method=method)
    assert (got_status, got["error"]) == (status, code) and got["detail"], got
    assert_unchanged(session, "bystander", np.zeros(3, np.float32), before)
    session.close()


@pytest.mark.parametrize("case", list(E_FILES))
def test_malformed_uploads_get_a_4xx_with_error_and_detail(tiny_server, case) -> None:
    filename, data, status, code = E_FILES[case]
    fields = {"robot_id": "bystander"}
    if case == "settings nested deeply":
        fields["settings"] = "[" * 100000
    body, ctype = multipart(fields, filename, data)
    session = open_session([tiny_server.zenoh_endpoint])
    before = snapshot(session, "bystander", np.zeros(3, np.float32))
    got_status, got = post(tiny_server, "/adapt", body, ctype)
    assert (got_status, got["error"]) == (status, code) and got["detail"], got
    assert_unchanged(session, "bystander", np.zeros(3, np.float32), before)
    session.close()


def test_the_openapi_document_describes_every_body(tiny_server) -> None:
    doc = json.loads(http(tiny_server, "/openapi.json")[1])
    adapt_body_doc = doc["paths"]["/adapt"]["post"]["requestBody"]["content"]
    assert set(adapt_body_doc) == {"application/json", "multipart/form-data"}
    assert "file" in adapt_body_doc["multipart/form-data"]["schema"]["properties"]
    assert {"AdaptBody", "DemoBody", "SettingsBody", "RegisterBody", "RollbackBody"} <= set(
        doc["components"]["schemas"]
    )
    assert "requestBody" in doc["paths"]["/robots/{robot_id}/rollback"]["post"]
