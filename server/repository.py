"""The model repository (KServe v2's and Triton's model repository extension, docs/protocol.md): load a bundle
under a model name, unload a name, list them; and, at start-up, the names the state directory records.

A load is checked in full before anything changes (spec, weights, the ONNX graph against the weights, the
embodiment file and --max-action-delta where the server has them, the base policy's finite weights): a refused
one leaves every name as it was. A name then serves the new bundle to new registrations and adaptations only:
each robot keeps the (bundle, policy) pair it has (`Robot.active`, one reference). One load or unload at a time.
"""

from __future__ import annotations

import logging
import re
import shutil
import threading
from collections.abc import Callable
from pathlib import Path, PurePosixPath
from typing import Any

from dmil_deploy.deploy.bundle import Bundle, BundleError, load_bundle
from dmil_deploy.deploy.graph import onnx_disagreement
from dmil_deploy.settings import InputError
from server.errors import ServerError
from server.rate_limit import RateLimit
from server.registry import Registry, Robot
from server.robot_json import StateError

log = logging.getLogger("dmil.server")
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")  # fullmatch; a name is a directory under --bundle-dir too


def check_name(name: str) -> None:
    if not NAME.fullmatch(name):
        raise ServerError(422, "bad_model_name", f"model name {name!r:.80} must match {NAME.pattern}")


class ModelRepository:
    def __init__(
        self, registry: Registry, stop: Callable[[Robot], None], bundle_dir: Path | None, cli: dict[str, Bundle],
        rate_limit: RateLimit | None, max_bytes: int,
    ) -> None:  # fmt: skip
        self.registry, self.stop, self.rate_limit, self.max_bytes = registry, stop, rate_limit, max_bytes
        self.bundle_dir = bundle_dir.resolve() if bundle_dir is not None else None
        self.cli = {name: b.digest for name, b in cli.items()}
        self.lock = threading.Lock()

    # -- load
    def load_dir(self, name: str, path: str | None) -> dict[str, Any]:
        """Load the bundle directory `path` (default: the name) under --bundle-dir."""
        check_name(name)
        src = self._source(path if path is not None else name)
        return self._load(name, lambda: self.registry.store.stage_dir(src, self.max_bytes))

    def load_tar(self, name: str, data: bytes) -> dict[str, Any]:
        check_name(name)
        return self._load(name, lambda: self.registry.store.stage_tar(data, self.max_bytes))

    def _source(self, rel: str) -> Path:
        if self.bundle_dir is None:
            raise ServerError(
                409, "no_bundle_dir",
                "this server has no --bundle-dir to load from: upload the bundle as a tar (application/x-tar)",
            )  # fmt: skip
        if rel.startswith("/") or "\\" in rel or ".." in PurePosixPath(rel).parts:
            raise ServerError(422, "bad_path", f"path {rel!r:.100}: relative to --bundle-dir, without '..'")
        src = (self.bundle_dir / rel).resolve()
        if not src.is_relative_to(self.bundle_dir):
            raise ServerError(422, "bad_path", f"path {rel!r:.100} leads out of --bundle-dir (a link)")
        if not src.is_dir():
            raise ServerError(404, "bundle_not_found", f"no bundle directory {rel!r:.100} under --bundle-dir")
        return src

    def _load(self, name: str, stage: Callable[[], Path]) -> dict[str, Any]:
        with self.lock:
            staged = stage()
            try:
                bundle = self._checked(name, staged)
                bundle.path = self.registry.store.commit(staged, bundle.digest)
            finally:
                shutil.rmtree(staged, ignore_errors=True)
            previous = self.registry.models.get(name)
            if previous is not None and previous.digest == bundle.digest:
                return self._loaded(name, previous, previous)
            self._serve(name, self.registry.bundles.get((name, bundle.digest)) or bundle)
            log.info("model %r now serves bundle %s (was %s)", name, bundle.digest[:12],
                     previous.digest[:12] if previous else "none")  # fmt: skip
            return self._loaded(name, self.registry.models[name], previous)

    def _checked(self, name: str, staged: Path) -> Bundle:
        """The staged bundle, loaded and checked in full, with its base policy (400 bad_bundle naming the file)."""
        try:
            bundle = load_bundle(staged)
            bundle.spec["name"] = name
            why = onnx_disagreement(staged / "hierarchy.onnx", bundle.params, bundle.normalizer, bundle.limits)
            if why is not None:
                raise BundleError(f"hierarchy.onnx: {why}")
            if self.rate_limit is not None:
                self.rate_limit.check({name: bundle.spec})
            self.registry.base_of(bundle)  # its base policy built (and refused if it cannot serve) before it serves
        except (BundleError, InputError, ValueError) as err:
            detail = str(getattr(err, "detail", err)).replace(f"{staged}/", "").replace(str(staged), "the bundle")
            raise ServerError(400, "bad_bundle", f"bundle for model {name!r} refused: {detail}") from None
        return bundle

    def _serve(self, name: str, bundle: Bundle | None) -> None:
        """Point the name at the bundle (None: unload it) and record it; a failed write leaves it as it was."""
        with self.registry.lock:
            previous = self.registry.models.get(name)
            self._point(name, bundle)
        try:
            self.write_record()
        except Exception:
            with self.registry.lock:
                self._point(name, previous)
            raise
        self.registry.forget_unused()

    def _point(self, name: str, bundle: Bundle | None) -> None:
        if bundle is None:
            self.registry.models.pop(name, None)
        else:
            self.registry.models[name] = self.registry.add(bundle)

    def write_record(self) -> None:
        self.registry.store.write_record({n: b.digest for n, b in self.registry.models.items()}, self.cli)

    def _loaded(self, name: str, bundle: Bundle, previous: Bundle | None) -> dict[str, Any]:
        older = [r.robot_id for r in self.registry.users(name) if r.active.bundle is not bundle]
        return {
            "name": name, "version": bundle.digest, "state": "READY",
            "replaced": previous.digest if previous is not None and previous is not bundle else None,
            "robots_on_older_bundles": sorted(older),  # they keep theirs until adapted again or rebound
        }  # fmt: skip

    # -- unload
    def unload(self, name: str, force: bool) -> dict[str, Any]:
        """Stop serving the name: refused (409 model_in_use) while robots are bound to it, unless `force`, which
        stops them (they hold) first. The robots stay registered, with their versions."""
        with self.lock:
            self.registry.model(name)  # 404 unknown_model
            with self.registry.lock:  # no robot registers between the count and the unload
                users = self.registry.users(name)
                if users and not force:
                    raise ServerError(
                        409, "model_in_use",
                        f"robots {sorted(r.robot_id for r in users)} are bound to model {name!r}: delete them, or "
                        "unload with parameters.force to stop them (they hold) first",
                    )  # fmt: skip
            stopped = [r.robot_id for r in users if not r.stopped]
            for robot in users:
                self.stop(robot)
            self._serve(name, None)
        log.info("model %r unloaded; robots stopped: %s", name, stopped)
        return {"name": name, "state": "UNAVAILABLE", "stopped": sorted(stopped)}

    # -- index
    def index(self, ready_only: bool) -> list[dict[str, Any]]:
        """Every bundle a name or a robot is served by, and the bundle directories under --bundle-dir not loaded."""
        current = {(n, b.digest) for n, b in self.registry.models.items()}
        entries = []
        for (name, digest), bundle in sorted(self.registry.bundles.items()):
            robots = sorted(r.robot_id for r in self.registry.users(name) if r.active.bundle is bundle)
            if (name, digest) in current:
                entries.append({"name": name, "version": digest, "state": "READY", "robots": robots})
            elif robots:
                entries.append(older_entry(name, digest, robots, self.registry.models.get(name)))
        if self.bundle_dir is not None and self.bundle_dir.is_dir():
            served = {n for n, _ in current}
            for d in sorted(self.bundle_dir.iterdir())[:1000]:
                if NAME.fullmatch(d.name) and d.name not in served and (d / "spec.json").is_file():
                    entries.append({"name": d.name, "state": "UNAVAILABLE", "reason": "not loaded (in --bundle-dir)"})
        return [e for e in entries if e["state"] == "READY"] if ready_only else entries


def older_entry(name: str, digest: str, robots: list[str], current: Bundle | None) -> dict[str, Any]:
    if current is None:
        reason = f"model {name!r} was unloaded: its robots hold until it is loaded again"
        return {"name": name, "version": digest, "state": "UNAVAILABLE", "reason": reason, "robots": robots}
    reason = f"an older bundle of {name!r}: serves the robots adapted from it; new ones get {current.digest[:12]}"
    return {"name": name, "version": digest, "state": "READY", "reason": reason, "robots": robots}


# -- start-up
def restore_models(registry: Registry, cli: dict[str, Bundle]) -> list[str]:
    """Serve what the state directory records, over --bundle (`cli`, already in `registry.models`): a name loaded
    or unloaded through the API stays so, unless its --bundle changed since the last start. Returns warnings."""
    store, warnings = registry.store, []
    for bundle in cli.values():
        store.keep(bundle)
    recorded, last_cli = store.read_record()
    now = {name: b.digest for name, b in cli.items()}
    for name in now:
        if name not in recorded and name in last_cli and now[name] == last_cli[name]:
            registry.models.pop(name)  # unloaded through the API, and its --bundle is unchanged
    for name, digest in recorded.items():
        if name in now and now[name] != last_cli.get(name):
            continue  # a --bundle given or changed since the last start wins
        try:
            registry.models[name] = registry.bundle(name, digest)
        except StateError as err:
            warnings.append(f"model {name!r} not restored: {err}")
    store.write_record({n: b.digest for n, b in registry.models.items()}, now)  # this start's --bundle
    return warnings


def clean_store(registry: Registry, cli: dict[str, Bundle]) -> None:
    """After the robots are restored: drop the kept bundles nothing refers to, and staging leftovers."""
    registry.store.clean({digest for _, digest in registry.referenced()} | {b.digest for b in cli.values()})
