"""Attachments are bounded before they are parsed: one of more than MAX_ATTACHMENT_BYTES, or nested deeper than
MAX_ATTACHMENT_DEPTH, is a ValueError naming the bound (so the server answers `bad_request`), never a RecursionError
(which the server could only answer `internal`). The parser's unit, and a real dmil-server over real Zenoh."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from server_harness import act_ok

from dmil_deploy.client import open_session
from dmil_deploy.protocol import (
    MAX_ATTACHMENT_BYTES,
    MAX_ATTACHMENT_DEPTH,
    act_key,
    check_depth,
    parse_attachment,
    spec_key,
)

pytestmark = pytest.mark.server

ROBOT = "arm-bounds"
OBS = np.zeros(3, "<f4")


def nested(depth: int) -> bytes:
    """{"seq": [[...]]}: `depth` levels in all, the object included."""
    return b'{"seq": ' + b"[" * (depth - 1) + b"]" * (depth - 1) + b"}"


DEEP_AND_HUGE = b'{"seq": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"  # 200 kB
DEEP_WITHIN_SIZE = nested(2000)  # 4 kB: deep enough for json's C parser to pass Python's recursion limit


# ---------------------------------------------------------------------------------------------------- the parser


def test_an_attachment_nested_too_deep_is_a_value_error_naming_the_depth() -> None:
    assert len(DEEP_WITHIN_SIZE) <= MAX_ATTACHMENT_BYTES
    for raw in (DEEP_WITHIN_SIZE, nested(MAX_ATTACHMENT_DEPTH + 1), b"[" * 2000):
        with pytest.raises(ValueError, match="depth limit"):
            parse_attachment(raw)


def test_an_attachment_over_the_size_limit_is_a_value_error_naming_the_size() -> None:
    shallow = json.dumps({"seq": 1, "pad": "x" * MAX_ATTACHMENT_BYTES}).encode()
    for raw in (DEEP_AND_HUGE, b"[" * 100_000 + b"]" * 100_000, shallow):
        with pytest.raises(ValueError, match="size limit"):
            parse_attachment(raw)


def test_attachments_within_the_bounds_parse_as_before() -> None:
    assert parse_attachment(nested(MAX_ATTACHMENT_DEPTH))["seq"] == [[[[[[[]]]]]]]
    brackets_in_a_string = json.dumps({"seq": 3, "nonce": "[{" * 500 + '\\"'}).encode()
    assert parse_attachment(brackets_in_a_string)["seq"] == 3  # 1000 brackets, none of them nesting
    at_size = b'{"seq": 1, "pad": "' + b"x" * (MAX_ATTACHMENT_BYTES - 21) + b'"}'
    assert len(at_size) == MAX_ATTACHMENT_BYTES and parse_attachment(at_size)["seq"] == 1
    assert parse_attachment(None) == {}


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.text(alphabet='[]{}"\\ ab\u00e9', max_size=6),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text('[]{}"\\a', max_size=3), inner, max_size=3),
    max_leaves=12,
)


def depth_of(value) -> int:
    if isinstance(value, list | dict):
        children = value.values() if isinstance(value, dict) else value
        return 1 + max(map(depth_of, children), default=0)
    return 0


@settings(max_examples=300, deadline=None, database=None)
@given(JSON_VALUES, st.integers(1, 6))
def test_the_depth_scan_agrees_with_the_structure(value, limit: int) -> None:
    """Brackets, quotes and backslashes inside strings never count; JSON's own structure always does."""
    raw = json.dumps(value, ensure_ascii=False).encode()
    if depth_of(value) > limit:
        with pytest.raises(ValueError, match="depth limit"):
            check_depth(raw, limit)
    else:
        check_depth(raw, limit)


# ---------------------------------------------------------------------------------------------------- the server


@pytest.fixture(scope="module")
def server(tiny_server):
    tiny_server.client.register(ROBOT)  # conftest: a real dmil-server with a small bundle
    return tiny_server


def error_reply(session, key: str, payload: bytes | None, attachment: bytes) -> dict:
    replies = list(session.get(key, payload=payload, attachment=attachment, timeout=5.0))
    assert len(replies) == 1 and replies[0].err is not None, replies
    return json.loads(replies[0].err.payload.to_bytes())


@pytest.mark.parametrize(
    ("attachment", "words"), [(DEEP_AND_HUGE, "size limit"), (DEEP_WITHIN_SIZE, "depth limit")], ids=["huge", "deep"]
)
def test_the_server_answers_a_deep_attachment_bad_request_and_keeps_serving(server, attachment, words) -> None:
    session = open_session([server.zenoh_endpoint])
    try:
        for key, payload in ((act_key(ROBOT), OBS.tobytes()), (spec_key(ROBOT), None)):
            err = error_reply(session, key, payload, attachment)
            assert err["error"] == "bad_request" and words in err["detail"], err
        action, meta = act_ok(session, ROBOT, OBS, seq=7)  # the next ordinary query is served
        assert meta["seq"] == 7 and action.shape == (2,) and np.isfinite(action).all()
    finally:
        session.close()
