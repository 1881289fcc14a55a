"""The registry: loaded models (bundles) and robots, the server's state, persisted in a state directory.

    <state>/robots/<robot_id>/robot.json        model, current version, stopped, history, reply key (written
                                                atomically, readable by the server's user only)
    <state>/robots/<robot_id>/v<N>.safetensors  the adapted hierarchy of version N (N >= 1; 0 is the base)

A version's weights are written and fsynced before robot.json names it, so a kill -9 at any moment leaves
robot.json pointing at a version that is complete on disk. Only the last `keep_versions` versions are kept.

Each robot stands alone: at start-up a robot whose state cannot be read, does not match its model, or points
outside the state directory is set aside as `failed` (with the reason), and every other robot is served. The
lifecycle operations of one robot (install, rollback, stop/resume, delete) hold that robot's `ops` lock, so
they never interleave; an operation on a robot that was deleted meanwhile is refused.
"""

from __future__ import annotations

import json
import re
import shutil
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import SafetensorError
from safetensors.torch import load_file

from dmil_deploy.deploy.bundle import Bundle, bundle_from_parts
from dmil_deploy.deploy.hierarchy_policy import HierarchyPolicy, meta_trained_policy
from dmil_deploy.files import atomic_write
from dmil_deploy.protocol import new_reply_key
from dmil_deploy.settings import BACKENDS
from server.errors import ServerError
from server.live import RobotLive
from server.robot_json import StateError, read_json_quietly, read_robot_json

ROBOT_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")  # matched with fullmatch (`$` would let a final newline through)


@dataclass
class Active:
    """What a robot is served by, swapped as one reference (atomic under the GIL)."""

    version: int
    policy: HierarchyPolicy


@dataclass
class Robot:
    robot_id: str
    model: str | None
    active: Active | None  # None only for a failed robot
    stopped: bool = False
    adapting: bool = False
    history: list[dict[str, Any]] = field(default_factory=list)
    last_action: np.ndarray | None = None  # what the robot was last sent (its gripper and absolute values are held)
    failure: str | None = None  # why a restored robot is set aside (it is then never served)
    reply_key: str = field(default_factory=new_reply_key, repr=False)  # signs its replies (protocol.sign)
    deleted: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)  # the adapting claim
    ops: threading.Lock = field(default_factory=threading.Lock)  # one lifecycle operation at a time
    # last_action is read and replaced under it, by this robot's act replies and its stop: one robot's acts never
    # wait on another's, and a stop's hold reference is never overwritten by a reply computed before the stop
    act_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    live: RobotLive = field(default_factory=RobotLive, repr=False)  # what the operator page shows (server/live.py)

    @contextmanager
    def adapting_claim(self) -> Iterator[None]:
        """One adaptation of this robot at a time: a second one while the first runs is refused (409 adapting)."""
        with self.lock:
            if self.adapting:
                raise ServerError(409, "adapting", f"robot {self.robot_id!r} is already adapting; one at a time")
            self.adapting = True
        try:
            yield
        finally:
            self.adapting = False

    @property
    def state(self) -> str:
        if self.failure is not None:
            return "failed"
        return "stopped" if self.stopped else ("adapting" if self.adapting else "serving")

    def describe(self) -> dict[str, Any]:
        out = {
            "robot_id": self.robot_id,
            "model": self.model,
            "version": self.active.version if self.active else None,
            "state": self.state,
            "stopped": self.stopped,
            "backend": self.active.policy.backend if self.active else None,
            "history": self.history,
        }
        if self.failure is not None:
            out["reason"] = self.failure
        return out


class Registry:
    """Models by name and robots by id; every change to a robot is persisted before it is acknowledged."""

    def __init__(
        self, models: dict[str, Bundle], state_dir: str | Path, keep_versions: int = 5, backend: str = "numpy"
    ) -> None:
        self.models = models
        self.base = {name: meta_trained_policy(b, backend) for name, b in models.items()}
        self.state_dir = Path(state_dir)
        self.keep_versions = max(1, keep_versions)
        self.robots: dict[str, Robot] = {}
        self.lock = threading.Lock()  # membership of `robots`
        (self.state_dir / "robots").mkdir(parents=True, exist_ok=True)
        self.root = (self.state_dir / "robots").resolve()

    # -- lookups
    def model(self, name: Any) -> str:
        if name is None:
            if len(self.models) == 1:
                return next(iter(self.models))
            raise ServerError(422, "model_required", f"several models are loaded ({sorted(self.models)}): name one")
        if not isinstance(name, str):
            raise ServerError(422, "bad_request", f"'model' must be a model name (a string), not {name!r:.80}")
        if name not in self.models:
            raise ServerError(404, "unknown_model", f"no model {name!r} is loaded (loaded: {sorted(self.models)})")
        return name

    def model_for(self, robot_id: str, name: Any) -> str:
        """The model a request about this robot means: the one named, else the robot's own, else the only one. A
        registered robot stays bound to its model: naming another is refused (409 bound_to_other_model)."""
        robot = self.robots.get(robot_id)
        if name is None and robot is not None and robot.model is not None:
            return robot.model
        resolved = self.model(name)
        if robot is not None and robot.model is not None and robot.model != resolved:
            raise ServerError(
                409, "bound_to_other_model",
                f"robot {robot_id!r} is bound to model {robot.model!r}, not {resolved!r}; delete it to rebind",
            )  # fmt: skip
        return resolved

    def robot(self, robot_id: str) -> Robot:
        check_robot_id(robot_id)
        robot = self.robots.get(robot_id)
        if robot is None:
            raise ServerError(404, "unknown_robot", f"robot {robot_id!r} is not registered on this server")
        return robot

    def serving(self, robot_id: str) -> Robot:
        """The robot, refusing one that was set aside at start-up."""
        return usable(self.robot(robot_id))

    # -- changes
    def register(self, robot_id: str, model: str | None) -> tuple[Robot, bool]:
        """Bind a robot to a model (the binding persists). Returns (robot, created)."""
        check_robot_id(robot_id)
        with self.lock:
            robot = self.robots.get(robot_id)
            if robot is not None:
                usable(robot)
            name = self.model_for(robot_id, model)
            if robot is not None:
                return robot, False
            robot = Robot(robot_id, name, Active(0, self.base[name]))
            self._dir(robot_id).mkdir(exist_ok=True)
            self._persist(robot)
            self.robots[robot_id] = robot
            return robot, True

    def install(self, robot: Robot, policy: HierarchyPolicy, weights: bytes, report: dict[str, Any]) -> int:
        """Persist the adapted weights (`weights`: the policy's parameters as safetensors bytes, written as they
        came from the adaptation), then switch the robot to them."""
        with robot.ops:
            self._alive(robot)
            version = max([h["version"] for h in robot.history], default=0) + 1
            atomic_write(self._dir(robot.robot_id) / f"v{version}.safetensors", lambda p: p.write_bytes(weights))
            # the backend is kept, so that a restart serves this version bit for bit as it was served
            entry = {"version": version, "created": time.time(), "backend": policy.backend, "report": report}
            self._commit(robot, history=[*robot.history, entry], active=Active(version, policy))
            self._prune(robot)
        return version

    def rollback(self, robot: Robot, version: int) -> None:
        with robot.ops:
            self._alive(robot)
            kept = {h["version"] for h in robot.history}
            if version != 0 and version not in kept:
                raise ServerError(
                    404,
                    "unknown_version",
                    f"robot {robot.robot_id!r} has no version {version} (kept: {[0, *sorted(kept)]})",
                )
            try:
                policy = self._policy(robot.robot_id, robot.model, version, robot.history)
            except StateError as err:
                raise ServerError(409, "version_unreadable", f"version {version} cannot be served: {err}") from err
            self._commit(robot, active=Active(version, policy))

    def set_stopped(self, robot: Robot, stopped: bool) -> None:
        with robot.ops:
            self._alive(robot)
            self._commit(robot, stopped=stopped)

    def delete(self, robot: Robot) -> None:
        with robot.ops:
            self._alive(robot)
            if robot.adapting:
                raise ServerError(409, "adapting", f"robot {robot.robot_id!r} is adapting; try again when it is done")
            robot.deleted = True
            with self.lock:
                if self.robots.get(robot.robot_id) is robot:
                    del self.robots[robot.robot_id]
            d = self._dir(robot.robot_id)
            if d.is_symlink():  # a failed robot whose directory pointed elsewhere: remove the link only
                d.unlink()
            else:
                shutil.rmtree(d, ignore_errors=True)

    def _alive(self, robot: Robot) -> None:
        if robot.deleted:
            raise ServerError(404, "unknown_robot", f"robot {robot.robot_id!r} was deleted meanwhile")

    # -- persistence
    def _commit(self, robot: Robot, **changes: Any) -> None:
        """Apply `changes` to the robot and persist them; if the write fails, the robot is left as it was."""
        previous = {k: getattr(robot, k) for k in changes}
        for k, v in changes.items():
            setattr(robot, k, v)
        try:
            self._persist(robot)
        except Exception:
            for k, v in previous.items():
                setattr(robot, k, v)
            raise

    def _dir(self, robot_id: str) -> Path:
        return self.state_dir / "robots" / robot_id

    def _persist(self, robot: Robot) -> None:
        meta = {
            "robot_id": robot.robot_id,
            "model": robot.model,
            "version": robot.active.version,
            "stopped": robot.stopped,
            "history": robot.history,
            "reply_key": robot.reply_key,
        }
        data = json.dumps(meta, indent=1, allow_nan=False).encode()  # never a NaN literal a restart cannot read

        def write(tmp: Path) -> None:
            tmp.write_bytes(data)
            tmp.chmod(0o600)  # it holds the robot's reply key

        atomic_write(self._dir(robot.robot_id) / "robot.json", write)

    def _prune(self, robot: Robot) -> None:
        versions = sorted(h["version"] for h in robot.history)
        drop = [v for v in versions[: -self.keep_versions] if v != robot.active.version]
        if not drop:
            return
        robot.history = [h for h in robot.history if h["version"] not in drop]
        self._persist(robot)
        for v in drop:
            (self._dir(robot.robot_id) / f"v{v}.safetensors").unlink(missing_ok=True)

    def _policy(self, robot_id: str, model: str, version: int, history: list[dict] | None = None) -> HierarchyPolicy:
        """The policy of a robot's version, checked (raises StateError saying why it cannot be served), on the
        backend it was installed with when the history says which."""
        if version == 0:
            return self.base[model]
        entry = next((h for h in history or [] if h.get("version") == version), {})
        backend = entry.get("backend") if entry.get("backend") in BACKENDS else self.base[model].backend
        path = self._inside(self._dir(robot_id) / f"v{version}.safetensors")
        if not path.is_file():
            raise StateError(f"the weights of version {version} ({path.name}) are missing")
        bundle = self.models[model]
        try:
            adapted = bundle_from_parts(bundle.spec, load_file(str(path)))
            return HierarchyPolicy(bundle, adapted.params, backend=backend)
        except (SafetensorError, OSError, ValueError) as err:  # BundleError and InputError are ValueErrors
            raise StateError(f"{path.name} cannot be served with model {model!r}: {err}") from err

    def _inside(self, path: Path) -> Path:
        resolved = path.resolve()
        if not resolved.is_relative_to(self.root):
            raise StateError(f"{path} points outside the state directory ({resolved})")
        return resolved

    def restore(self) -> list[str]:
        """Reload every persisted robot at its last committed version; a robot that cannot be is set aside as
        failed. Returns one warning per robot set aside or skipped."""
        warnings = []
        for robot_dir in sorted((self.state_dir / "robots").iterdir()):
            robot_id = robot_dir.name
            if not robot_dir.is_dir() or robot_id.startswith("."):
                continue
            if not ROBOT_ID.fullmatch(robot_id):
                warnings.append(f"{robot_dir}: not a robot id ([A-Za-z0-9_-]{{1,64}}); ignored")
                continue
            try:
                robot = self._restore_one(robot_id)
            except StateError as err:
                meta = read_json_quietly(robot_dir / "robot.json")
                model = meta.get("model") if isinstance(meta.get("model"), str) else None
                robot = Robot(robot_id, model, None, failure=str(err))
                warnings.append(f"robot {robot_id!r} set aside (state: failed): {err}")
            self.robots[robot_id] = robot
        return warnings

    def _restore_one(self, robot_id: str) -> Robot:
        robot_dir = self._inside(self._dir(robot_id))
        for tmp in robot_dir.glob(".*.tmp"):  # a write that a crash interrupted
            tmp.unlink()
        meta = read_robot_json(self._inside(robot_dir / "robot.json"), robot_id)
        if meta["model"] not in self.models:
            raise StateError(f"its model {meta['model']!r} is not loaded (loaded: {sorted(self.models)})")
        policy = self._policy(robot_id, meta["model"], meta["version"], meta["history"])
        robot = Robot(
            robot_id,
            meta["model"],
            Active(meta["version"], policy),
            stopped=meta["stopped"],
            history=meta["history"],
            reply_key=meta.get("reply_key") or new_reply_key(),
        )
        if "reply_key" not in meta:  # state written before reply keys: the robot gets one now
            self._persist(robot)
        return robot


def usable(robot: Robot) -> Robot:
    if robot.failure is not None:
        raise ServerError(
            409,
            "robot_failed",
            f"robot {robot.robot_id!r} was set aside at start-up ({robot.failure}); DELETE it to start over",
        )
    return robot


def check_robot_id(robot_id: Any) -> None:
    if not isinstance(robot_id, str) or not ROBOT_ID.fullmatch(robot_id):
        raise ServerError(422, "bad_robot_id", f"robot id {robot_id!r:.80} must match [A-Za-z0-9_-]{{1,64}}")
