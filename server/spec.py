"""What the server tells about a model and a robot: a robot's spec (dims, bounds, observation range and limits,
hold action, control rate, version), the same over HTTP (`GET /robots/{id}/spec`) and Zenoh (`.../spec`), and a
model's metadata in the KServe v2 style (`GET /v2/models/{name}`)."""

from __future__ import annotations

from typing import Any

from dmil_deploy.deploy.bundle import Bundle
from dmil_deploy.protocol import PROTOCOL
from server.registry import Registry, Robot


def robot_spec(registry: Registry, robot: Robot) -> dict:
    """What a robot needs to talk to the server: dims, bounds, observation range and limits, hold action,
    control rate, version."""
    bundle = robot.active.bundle  # its own, which its model name may no longer serve
    spec = bundle.spec
    keys = (
        "name",
        "embodiment",
        "obs_dim",
        "act_dim",
        "obs_keys",
        "obs_names",
        "act_names",
        "obs_bounds",
        "act_bounds",
        "channels",
        "hold_action",
        "control_rate_hz",
        "num_skills",
    )
    return {
        "protocol": PROTOCOL,
        "robot_id": robot.robot_id,
        "model": robot.model,
        "version": robot.active.version,
        "stopped": robot.stopped,
        **{k: spec[k] for k in keys},
        "obs_limits": obs_limits_dict(bundle),
    }


def obs_limits_dict(bundle: Bundle) -> dict[str, list[float]]:
    """The observations a demonstration may hold, and what `act` clamps observations to."""
    return {"low": bundle.limits.obs_low.tolist(), "high": bundle.limits.obs_high.tolist()}


def model_metadata(bundle: Bundle) -> dict[str, Any]:
    spec = bundle.spec
    return {
        "name": spec["name"],
        "versions": [bundle.digest],  # the content hash of the bundle the name serves
        "platform": "dmil-hierarchy",
        "inputs": [{"name": "observation", "datatype": "FP32", "shape": [-1, spec["obs_dim"]]}],
        "outputs": [
            {"name": "action", "datatype": "FP32", "shape": [-1, spec["act_dim"]]},
            {"name": "skill", "datatype": "INT64", "shape": [-1]},
            {"name": "skill_probs", "datatype": "FP32", "shape": [-1, spec["num_skills"]]},
        ],
        "parameters": {
            **{
                k: spec[k]
                for k in (
                    "embodiment",
                    "control_rate_hz",
                    "num_skills",
                    "obs_keys",
                    "channels",
                    "hold_action",
                    "obs_bounds",
                    "act_bounds",
                    "adaptation",
                )
            },
            "obs_limits": obs_limits_dict(bundle),
        },
    }
