"""What the server-safety tests share: the shipped bundles, a request body, the adaptation counters, and the check
that a robot serves what it served before."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
from server_harness import act_ok, http

ROOT = Path(__file__).resolve().parents[1]
ML45, PANDA = str(ROOT / "bundles" / "metaworld-ml45"), str(ROOT / "bundles" / "panda")
KITCHEN = str(ROOT / "bundles" / "kitchen")
JSON = "application/json"


def adapt_body(robot_id: str, obs, act, **extra) -> bytes:
    demo = {"observations": np.asarray(obs).tolist(), "actions": np.asarray(act).tolist()}
    return json.dumps({"robot_id": robot_id, "demonstrations": [demo], **extra}).encode()


def adaptations(server, outcome: str) -> int:
    text = http(server, "/metrics")[1].decode()
    match = re.search(rf'dmil_adaptations_total{{outcome="{outcome}"}} (\d+)', text)
    return int(match[1]) if match else 0


def snapshot(session, robot_id: str, obs: np.ndarray) -> tuple[np.ndarray, int]:
    action, meta = act_ok(session, robot_id, obs)
    return action, meta["version"]


# A restart measures again which act backend is fastest (numpy, onnxruntime or torch); they agree to ~1e-7.
ACROSS_RESTART = 1e-5


def assert_unchanged(
    session, robot_id: str, obs: np.ndarray, before: tuple[np.ndarray, int], atol: float = 0.0
) -> None:
    """The robot serves the same version and action (bit for bit within one server process)."""
    action, version = snapshot(session, robot_id, obs)
    assert version == before[1]
    np.testing.assert_allclose(action, before[0], rtol=0, atol=atol)


def tiny_demo(seed: int = 0, steps: int = 30) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (steps, 3)).astype(np.float32), rng.uniform(-0.5, 0.5, (steps, 2)).astype(np.float32)
