"""Loaded models (bundles) and robots: the server's state, persisted in a state directory.

    <state>/robots/<robot_id>/robot.json        model, current version, stopped, history (written atomically)
    <state>/robots/<robot_id>/v<N>.safetensors  the adapted hierarchy of version N (N >= 1; 0 is the base)

A version's weights are written and fsynced before robot.json names it, so a kill -9 at any moment leaves
robot.json pointing at a version that is complete on disk. Only the last `keep_versions` versions are kept.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.torch import load_file, save_file

from dmil_deploy.bundle import Bundle, bundle_from_parts
from dmil_deploy.runtime import AdaptedPolicy, base_policy

ROBOT_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


class ServerError(Exception):
    """An error with an HTTP status and a machine-readable code."""

    def __init__(self, status: int, code: str, detail: str) -> None:
        super().__init__(detail)
        self.status, self.code, self.detail = status, code, detail


@dataclass
class Active:
    """What a robot is served by, swapped as one reference (atomic under the GIL)."""

    version: int
    policy: AdaptedPolicy


@dataclass
class Robot:
    robot_id: str
    model: str
    active: Active
    stopped: bool = False
    adapting: bool = False
    history: list[dict[str, Any]] = field(default_factory=list)
    last_action: np.ndarray | None = None  # what the robot was last sent (its gripper value is held)
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def state(self) -> str:
        return "stopped" if self.stopped else ("adapting" if self.adapting else "serving")

    def describe(self) -> dict[str, Any]:
        return {
            "robot_id": self.robot_id,
            "model": self.model,
            "version": self.active.version,
            "state": self.state,
            "stopped": self.stopped,
            "backend": self.active.policy.backend,
            "history": self.history,
        }


def atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Registry:
    """Models by name and robots by id; every change to a robot is persisted before it is acknowledged."""

    def __init__(self, models: dict[str, Bundle], state_dir: str | Path, keep_versions: int = 5) -> None:
        self.models = models
        self.base = {name: base_policy(b) for name, b in models.items()}
        self.state_dir = Path(state_dir)
        self.keep_versions = max(1, keep_versions)
        self.robots: dict[str, Robot] = {}
        self.lock = threading.Lock()
        (self.state_dir / "robots").mkdir(parents=True, exist_ok=True)

    # -- lookups
    def model(self, name: str | None) -> str:
        if name is None:
            if len(self.models) == 1:
                return next(iter(self.models))
            raise ServerError(422, "model_required", f"several models are loaded ({sorted(self.models)}): name one")
        if name not in self.models:
            raise ServerError(404, "unknown_model", f"no model {name!r} is loaded (loaded: {sorted(self.models)})")
        return name

    def robot(self, robot_id: str) -> Robot:
        check_robot_id(robot_id)
        robot = self.robots.get(robot_id)
        if robot is None:
            raise ServerError(404, "unknown_robot", f"robot {robot_id!r} is not registered on this server")
        return robot

    # -- changes
    def register(self, robot_id: str, model: str | None) -> tuple[Robot, bool]:
        """Bind a robot to a model (the binding persists). Returns (robot, created)."""
        check_robot_id(robot_id)
        name = self.model(model)
        with self.lock:
            robot = self.robots.get(robot_id)
            if robot is not None:
                if model is not None and robot.model != name:
                    raise ServerError(
                        409,
                        "bound_to_other_model",
                        f"robot {robot_id!r} is bound to model {robot.model!r}; delete it to rebind",
                    )
                return robot, False
            robot = Robot(robot_id, name, Active(0, self.base[name]))
            self.robots[robot_id] = robot
            self._persist(robot)
            return robot, True

    def install(self, robot: Robot, policy: AdaptedPolicy, report: dict[str, Any]) -> int:
        """Persist the adapted weights, then switch the robot to them."""
        version = max([h["version"] for h in robot.history], default=0) + 1
        tensors = {f"high.{k}": v.contiguous() for k, v in policy.params.high.items()}
        tensors |= {f"skills.{k}": v.contiguous() for k, v in policy.params.skills.items()}
        path = self._dir(robot.robot_id) / f"v{version}.safetensors"
        tmp = path.with_name(f".{path.name}.tmp")
        save_file(tensors, str(tmp))
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
        entry = {"version": version, "created": time.time(), "report": report}
        with robot.lock:
            robot.history.append(entry)
            previous = robot.active
            robot.active = Active(version, policy)
            try:
                self._persist(robot)
            except Exception:
                robot.history.pop()
                robot.active = previous
                raise
        self._prune(robot)
        return version

    def rollback(self, robot: Robot, version: int) -> None:
        kept = {h["version"] for h in robot.history}
        if version != 0 and version not in kept:
            raise ServerError(
                404,
                "unknown_version",
                f"robot {robot.robot_id!r} has no version {version} (kept: {[0, *sorted(kept)]})",
            )
        policy = self.base[robot.model] if version == 0 else self._load_version(robot.robot_id, robot.model, version)
        with robot.lock:
            previous = robot.active
            robot.active = Active(version, policy)
            try:
                self._persist(robot)
            except Exception:
                robot.active = previous
                raise

    def set_stopped(self, robot: Robot, stopped: bool) -> None:
        with robot.lock:
            robot.stopped = stopped
            self._persist(robot)

    def delete(self, robot: Robot) -> None:
        with self.lock:
            self.robots.pop(robot.robot_id, None)
            d = self._dir(robot.robot_id)
            for p in d.glob("*"):
                p.unlink()
            d.rmdir()

    # -- persistence
    def _dir(self, robot_id: str) -> Path:
        d = self.state_dir / "robots" / robot_id
        d.mkdir(parents=True, exist_ok=True)
        return d

    def _persist(self, robot: Robot) -> None:
        meta = {
            "robot_id": robot.robot_id,
            "model": robot.model,
            "version": robot.active.version,
            "stopped": robot.stopped,
            "history": robot.history,
        }
        atomic_write(self._dir(robot.robot_id) / "robot.json", json.dumps(meta, indent=1).encode())

    def _prune(self, robot: Robot) -> None:
        with robot.lock:
            versions = sorted(h["version"] for h in robot.history)
            drop = [v for v in versions[: -self.keep_versions] if v != robot.active.version]
            if not drop:
                return
            robot.history = [h for h in robot.history if h["version"] not in drop]
            self._persist(robot)
        for v in drop:
            (self._dir(robot.robot_id) / f"v{v}.safetensors").unlink(missing_ok=True)

    def _load_version(self, robot_id: str, model: str, version: int) -> AdaptedPolicy:
        bundle = self.models[model]
        tensors = load_file(str(self._dir(robot_id) / f"v{version}.safetensors"))
        adapted = bundle_from_parts(bundle.spec, tensors)
        return AdaptedPolicy(bundle, adapted.params)

    def restore(self) -> list[str]:
        """Reload every persisted robot at its last committed version. Returns warnings."""
        warnings = []
        for meta_path in sorted((self.state_dir / "robots").glob("*/robot.json")):
            meta = json.loads(meta_path.read_text())
            for tmp in meta_path.parent.glob(".*.tmp"):  # a write that a crash interrupted
                tmp.unlink()
            if meta["model"] not in self.models:
                warnings.append(f"robot {meta['robot_id']!r}: model {meta['model']!r} is not loaded; not served")
                continue
            version = int(meta["version"])
            policy = (
                self.base[meta["model"]]
                if version == 0
                else self._load_version(meta["robot_id"], meta["model"], version)
            )
            self.robots[meta["robot_id"]] = Robot(
                meta["robot_id"],
                meta["model"],
                Active(version, policy),
                stopped=bool(meta["stopped"]),
                history=meta["history"],
            )
        return warnings


def check_robot_id(robot_id: str) -> None:
    if not ROBOT_ID.match(robot_id):
        raise ServerError(422, "bad_robot_id", f"robot id {robot_id!r} must match [A-Za-z0-9_-]{{1,64}}")
