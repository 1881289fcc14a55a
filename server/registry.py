"""The registry: loaded models (bundles) and robots, the server's state, persisted in a state directory.

    <state>/robots/<robot_id>/robot.json        model, current version, stopped, history, reply key (written
                                                atomically, readable by the server's user only)
    <state>/robots/<robot_id>/v<N>.safetensors  the adapted hierarchy of version N (N >= 1; 0 is the base)
    <state>/bundles/, <state>/models.json       the bundles served and which each name serves (bundle_store.py)

A model is a name and a bundle (its content hash, `Bundle.digest`). `models` holds the bundle each name serves
to new registrations and adaptations; `bundles` every bundle a robot is served by, so that a robot adapted from
a bundle its name no longer serves keeps its policy (robot.json records the hash of its bundle, each history
entry the hash of the bundle it was adapted from). Version 0 is the base of the bundle the robot serves.

A version's weights are written and fsynced before robot.json names it, so a kill -9 at any moment leaves
robot.json pointing at a version that is complete on disk. Only the last `keep_versions` versions are kept.

Each robot stands alone: at start-up a robot whose state cannot be read, does not match its model, or points
outside the state directory is set aside as `failed` (with the reason), and every other robot is served. The
lifecycle operations of one robot (install, rollback, stop/resume, delete) hold that robot's `ops` lock, so
they never interleave; an operation on a robot that was deleted meanwhile is refused.
"""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path
from typing import Any

from safetensors import SafetensorError
from safetensors.torch import load_file

from dmil_deploy.deploy.bundle import Bundle, BundleError, bundle_from_parts, lookup_bytes, lookup_states
from dmil_deploy.deploy.hierarchy_policy import HierarchyPolicy, meta_trained_policy
from dmil_deploy.files import atomic_write
from dmil_deploy.protocol import new_reply_key
from dmil_deploy.settings import BACKENDS
from server.bundle_store import BundleStore
from server.errors import ServerError
from server.robot import ROBOT_ID, Active, Robot, check_robot_id, usable
from server.robot_json import StateError, read_json_quietly, read_robot_json

__all__ = ["ROBOT_ID", "Active", "Registry", "Robot", "check_robot_id", "usable"]

Key = tuple[str, str]  # (model name, bundle digest): one bundle's files may be served under several names


def key_of(bundle: Bundle) -> Key:
    return bundle.name, bundle.digest


class Registry:
    """Models by name and robots by id; every change to a robot is persisted before it is acknowledged."""

    def __init__(
        self, models: dict[str, Bundle], state_dir: str | Path, keep_versions: int = 5, backend: str = "numpy"
    ) -> None:
        self.state_dir, self.backend = Path(state_dir), backend
        self.store = BundleStore(self.state_dir)
        self.bundles: dict[Key, Bundle] = {}  # every bundle a robot may be served by
        self.base: dict[Key, HierarchyPolicy] = {}  # each one's meta-trained policy (version 0)
        self.models = {name: self.add(b) for name, b in models.items()}  # what each name serves to new robots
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
        if robot is not None and robot.model is not None and robot.model not in self.models:
            raise ServerError(
                409, "model_unloaded",
                f"robot {robot_id!r} is bound to model {robot.model!r}, which was unloaded: load it again or delete it",
            )  # fmt: skip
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

    def add(self, bundle: Bundle) -> Bundle:
        """Serve robots from this bundle (with its base policy); the one already held under its key, if any."""
        key = key_of(bundle)
        if key not in self.bundles:
            self.base[key] = meta_trained_policy(bundle, self.backend)
            self.bundles[key] = bundle
        return self.bundles[key]

    def bundle(self, name: str, digest: str) -> Bundle:
        """The bundle of this name and hash, from those held or those kept in the state directory (StateError)."""
        held = self.bundles.get((name, digest))
        if held is not None:
            return held
        try:
            return self.add(self.store.load(name, digest))
        except BundleError as err:
            raise StateError(f"its bundle {digest[:12]} of model {name!r} cannot be loaded: {err}") from err

    def users(self, name: str) -> list[Robot]:
        """The robots bound to this model name (any of its bundles), but those set aside."""
        return [r for r in list(self.robots.values()) if r.model == name and r.failure is None]

    def referenced(self) -> set[Key]:
        """The bundles something serves or may serve again: a name, a robot, a version a robot keeps."""
        keys = {key_of(b) for b in self.models.values()}
        for r in list(self.robots.values()):
            if r.active is not None:
                keys.add(key_of(r.active.bundle))
                keys |= {(r.active.bundle.name, h["bundle"]) for h in r.history if isinstance(h.get("bundle"), str)}
        return keys

    def forget_unused(self) -> None:
        """Let go of the bundles nothing refers to any more (their files stay kept until the next start)."""
        for key in set(self.bundles) - self.referenced():
            self.bundles.pop(key, None)
            self.base.pop(key, None)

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
            robot = Robot(robot_id, name, Active(0, self.base_of(self.models[name])))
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
            if policy.lookup is not None:  # the demonstration states a conditioned policy looks its condition up in
                states = lookup_bytes(policy.lookup)
                where = self._dir(robot.robot_id) / f"v{version}.lookup.safetensors"
                atomic_write(where, lambda p: p.write_bytes(states))
            atomic_write(self._dir(robot.robot_id) / f"v{version}.safetensors", lambda p: p.write_bytes(weights))
            # the backend is kept, so that a restart serves this version bit for bit as it was served
            entry = {"version": version, "created": time.time(), "backend": policy.backend, "report": report,
                     "bundle": policy.bundle.digest}  # fmt: skip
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
                policy = self._policy(robot.robot_id, robot.active.bundle, version, robot.history)
            except StateError as err:
                raise ServerError(409, "version_unreadable", f"version {version} cannot be served: {err}") from err
            self._commit(robot, active=Active(version, policy))

    def rebind(self, robot: Robot, name: str) -> bool:
        """Serve the robot the base (version 0) of the bundle its model name serves now; its history is kept.
        Returns whether that changed anything."""
        with robot.ops:
            self._alive(robot)
            if robot.adapting:
                raise ServerError(409, "adapting", f"robot {robot.robot_id!r} is adapting; try again when it is done")
            bundle = self.models[self.model_for(robot.robot_id, name)]
            if robot.active.bundle is bundle and robot.active.version == 0:
                return False
            self._commit(robot, active=Active(0, self.base_of(bundle)))
            return True

    def base_of(self, bundle: Bundle) -> HierarchyPolicy:
        """The bundle's meta-trained policy, one for every robot bound to it; but a policy that looks its condition
        up in the demonstrations its bundle carries (an adapted policy saved as a bundle) keeps where each robot is
        in them, so each robot gets its own."""
        base = self.base[key_of(self.add(bundle))]
        return base if base.lookup is None else meta_trained_policy(base.bundle, base.backend)

    def set_stopped(self, robot: Robot, stopped: bool) -> None:
        with robot.ops:
            self._alive(robot)
            self._commit(robot, stopped=stopped)
            if not stopped and robot.active is not None:  # a stop ends the episode: a conditioned policy starts over
                robot.active.policy.reset()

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
            "bundle": robot.active.bundle.digest,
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
            (self._dir(robot.robot_id) / f"v{v}.lookup.safetensors").unlink(missing_ok=True)

    def _policy(self, robot_id: str, bundle: Bundle, version: int, history: list[dict]) -> HierarchyPolicy:
        """The policy of a robot's version, checked (raises StateError saying why it cannot be served), on the
        backend it was installed with when the history says which: version 0 is the base of `bundle`, another
        is adapted from the bundle its history entry names (written before hashes: `bundle`)."""
        if version == 0:
            return self.base_of(bundle)
        entry = next((h for h in history if h.get("version") == version), {})
        if isinstance(entry.get("bundle"), str):
            bundle = self.bundle(bundle.name, entry["bundle"])
        backend = entry.get("backend") if entry.get("backend") in BACKENDS else self.base_of(bundle).backend
        path = self._inside(self._dir(robot_id) / f"v{version}.safetensors")
        if not path.is_file():
            raise StateError(f"the weights of version {version} ({path.name}) are missing")
        model = bundle.name
        try:
            adapted = bundle_from_parts(bundle.spec, load_file(str(path)))
            lookup = self._lookup(robot_id, bundle, version)
            return HierarchyPolicy(bundle, adapted.params, backend=backend, lookup=lookup)
        except (SafetensorError, OSError, ValueError) as err:  # BundleError and InputError are ValueErrors
            raise StateError(f"{path.name} cannot be served with model {model!r}: {err}") from err

    def _lookup(self, robot_id: str, bundle: Bundle, version: int):
        """A conditioned version's lookup, in the demonstration states it was adapted on (None: not conditioned)."""
        if bundle.normalizer.condition is None:
            return None
        path = self._inside(self._dir(robot_id) / f"v{version}.lookup.safetensors")
        if not path.is_file():
            raise StateError(f"the demonstration states of version {version} ({path.name}) are missing")
        states, select = lookup_states(path)
        return bundle.lookup(states=states, select=select)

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
        if "bundle" in meta:
            bundle = self.bundle(meta["model"], meta["bundle"])
        elif meta["model"] in self.models:  # written before bundles had hashes: what its model name serves
            bundle = self.models[meta["model"]]
        else:
            raise StateError(f"its model {meta['model']!r} is not loaded (loaded: {sorted(self.models)})")
        policy = self._policy(robot_id, bundle, meta["version"], meta["history"])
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
