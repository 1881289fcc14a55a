"""The act path's signing and attachments are built by hand for speed (benchmarks/act_signing.py); the bytes on the
wire must stay those of the plain definitions: `json.dumps` of the attachment, and HMAC-SHA256 (`hmac.new`) of the
length-prefixed JSON parts (docs/protocol.md). An old client or server computes them that way."""

from __future__ import annotations

import hashlib
import hmac
import itertools
import json

import numpy as np
import pytest

from dmil_deploy.protocol import Signer, new_reply_key, query_attachment, sign, signer, verify


def reference_sign(key, kind: str, robot_id: str, *parts) -> str:
    message = b""
    for part in (kind, robot_id, *parts):
        data = part if isinstance(part, bytes) else json.dumps(part, allow_nan=False).encode()
        message += len(data).to_bytes(8, "big") + data
    return hmac.new(bytes.fromhex(key) if isinstance(key, str) else key, message, hashlib.sha256).hexdigest()


VALUES = [0, 7, -5, 2**70, "abc", 'a"b', "é\n", "", None, True, False, 1.5, [1, 2], {"a": 1}]


@pytest.mark.parametrize("budget", [None, 10000.0, 10000, 12.345, float("inf"), np.float64(3.14159)])
def test_a_query_attachment_is_the_json_that_json_dumps_writes(budget) -> None:
    for seq, nonce, mac in itertools.product([*VALUES, float("nan")], [None, "0123abcd", "é", 7], [None, "ff" * 32]):
        raw = query_attachment(seq, nonce, mac, budget)
        meta = {"seq": seq, **{k: v for k, v in (("nonce", nonce), ("mac", mac)) if v is not None}}
        if budget is not None:
            meta |= {"budget_us": round(budget, 1), "sent_us": json.loads(raw)["sent_us"]}
        assert raw == json.dumps(meta).encode()


@pytest.mark.parametrize("key", [new_reply_key(), bytes(range(32)), bytes(100), b"short"])
def test_signatures_are_hmac_sha256_of_the_length_prefixed_parts(key) -> None:
    action = np.arange(4, dtype="<f4").tobytes()
    messages = [(), ("nonce",), ("nonce", 5, action), ("nonce", 5, 3, 1, False, action), *[(v,) for v in VALUES]]
    for parts in messages:
        for kind in ("act-query", "act-reply", "spec-reply"):
            mac = reference_sign(key, kind, "robot-1", *parts)
            assert sign(key, kind, "robot-1", *parts) == mac
            assert verify(mac, key, kind, "robot-1", *parts)
            assert not verify(mac, key, kind, "robot-2", *parts)
            if parts:
                assert Signer(key, kind, "robot-1", parts[0]).mac(*parts[1:]) == mac
                assert signer(key, kind, "robot-1", parts[0]).verify(mac, *parts[1:])
                assert not Signer(key, kind, "robot-1", parts[0]).verify(mac, *parts[1:], b"")


def test_a_part_that_is_not_strict_json_never_verifies() -> None:
    key = new_reply_key()
    assert not verify(sign(key, "act-query", "r", "n", 1), key, "act-query", "r", "n", float("nan"))
    assert not Signer(key, "act-query", "r", "n").verify(sign(key, "act-query", "r", "n", 1), float("nan"))
    assert not verify(None, key, "act-query", "r", "n", 1) and not verify(12, key, "act-query", "r", "n", 1)
    assert sign(key, "act-query", "r", [1], 2) == reference_sign(key, "act-query", "r", [1], 2)  # a nonce not kept
