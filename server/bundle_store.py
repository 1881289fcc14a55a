"""The server's own copies of the bundles it serves, and the record of which bundle each model name serves:

    <state>/bundles/<digest>/   a bundle's three files, named by their content hash (dmil_deploy.deploy.bundle
                                .bundle_digest): never changed once in place, shared by every name that loads them
    <state>/models.json         {"models": {name: digest}, "cli": {name: digest}}, written atomically

A load is staged in `<state>/bundles/.staging-*`, checked there, renamed into place, and only then named in
models.json: a kill -9 at any moment leaves the record of before (and at most a staging directory, removed at the
next start). "cli" is what --bundle gave at the last start, so that a --bundle changed since wins over the
record, and one unchanged does not undo the loads and unloads made through the API.
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import tarfile
import tempfile
from pathlib import Path, PurePosixPath

from dmil_deploy.deploy.bundle import (
    ALL_FILES,
    FILES,
    OPTIONAL_FILES,
    Bundle,
    BundleError,
    bundle_digest,
    files_of,
    load_bundle,
)
from dmil_deploy.files import atomic_write
from server.errors import ServerError

DIGEST = re.compile(r"[0-9a-f]{64}")


class BundleStore:
    def __init__(self, state_dir: Path) -> None:
        self.root = Path(state_dir) / "bundles"
        self.record_path = Path(state_dir) / "models.json"
        self.root.mkdir(parents=True, exist_ok=True)

    # -- staging: a bundle's files copied into a private directory, from a directory or a tar
    def stage_dir(self, src: Path, max_bytes: int) -> Path:
        """Copy the bundle's files (regular files only, no links) into a staging directory."""
        sizes = {}
        names = FILES + tuple(n for n in OPTIONAL_FILES if (src / n).exists() or (src / n).is_symlink())
        for name in names:
            f = src / name
            if f.is_symlink() or not f.is_file():
                raise ServerError(400, "bad_bundle", f"{src.name}/{name}: missing or not a regular file")
            sizes[name] = f.stat().st_size
        check_size(sum(sizes.values()), max_bytes)
        stage = self._staging()
        for name in names:
            shutil.copyfile(src / name, stage / name, follow_symlinks=False)
        return stage

    def stage_tar(self, data: bytes, max_bytes: int) -> Path:
        """Write a tar's bundle files into a staging directory, refusing anything else in it (tar_files)."""
        files = tar_files(data, max_bytes)
        stage = self._staging()
        for name, content in files.items():
            (stage / name).write_bytes(content)
        return stage

    def _staging(self) -> Path:
        return Path(tempfile.mkdtemp(prefix=".staging-", dir=self.root))

    def commit(self, stage: Path, digest: str) -> Path:
        """Move a checked staging directory into place under its digest (fsynced first); returns its path."""
        final = self.root / digest
        if final.is_dir():  # the same files are already kept
            shutil.rmtree(stage, ignore_errors=True)
            return final
        for name in files_of(stage):
            with open(stage / name, "rb") as fh:
                os.fsync(fh.fileno())
        os.chmod(stage, 0o755)
        os.replace(stage, final)
        return final

    def keep(self, bundle: Bundle) -> None:
        """A copy of a bundle served from elsewhere (--bundle), so that a robot bound to it survives the path's
        files changing."""
        if bundle.path is not None and not (self.root / bundle.digest).is_dir():
            stage = self.stage_dir(bundle.path, 1 << 40)
            self.commit(stage, bundle_digest(stage))

    def load(self, name: str, digest: str) -> Bundle:
        """A kept bundle, served under `name`; BundleError when it is not kept, or its files changed."""
        path = self.root / digest
        if not DIGEST.fullmatch(digest) or not path.is_dir():
            raise BundleError(f"bundle {digest[:12]} is not kept in {self.root}")
        bundle = load_bundle(path)
        if bundle.digest != digest:
            raise BundleError(f"{path}: its files changed (their hash is {bundle.digest[:12]} now)")
        bundle.spec["name"] = name
        return bundle

    # -- the record
    def read_record(self) -> tuple[dict[str, str], dict[str, str]]:
        """(models, cli) as last written; none yet: two empty maps."""
        if not self.record_path.is_file():
            return {}, {}
        try:
            record = json.loads(self.record_path.read_bytes())
            return dict(record["models"]), dict(record["cli"])
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise BundleError(f"{self.record_path}: unreadable ({err}); move it away to start from --bundle") from err

    def write_record(self, models: dict[str, str], cli: dict[str, str]) -> None:
        data = json.dumps({"models": models, "cli": cli}, indent=1, sort_keys=True).encode()
        atomic_write(self.record_path, lambda p: p.write_bytes(data))

    def clean(self, referenced: set[str]) -> None:
        """Remove staging leftovers and the kept bundles nothing refers to."""
        for d in self.root.iterdir():
            if d.name.startswith(".staging-") or (DIGEST.fullmatch(d.name) and d.name not in referenced):
                shutil.rmtree(d, ignore_errors=True)


def check_size(total: int, max_bytes: int) -> None:
    if total > max_bytes:
        raise ServerError(413, "too_large", f"the bundle's files hold {total} bytes, over {max_bytes} (--max-body-mb)")


def tar_files(data: bytes, max_bytes: int) -> dict[str, bytes]:
    """The bundle's files of a tar (optionally compressed), at its top level or in one directory. Refused (400
    bad_tar): a member that is a link, a device or anything but a file or that one directory, an absolute path or
    one with '..', a file that is not one of the bundle's, a duplicate, more than the bundle's bytes."""
    files: dict[str, bytes] = {}
    total = 0
    try:
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:*") as tar:
            for n, member in enumerate(tar):
                if n >= 2 * len(ALL_FILES) + 2:
                    raise ServerError(400, "bad_tar", "the tar holds more than a bundle's files")
                name = tar_member_name(member)
                if name is None:  # the directory that holds the files
                    continue
                total += member.size
                check_size(total, max_bytes)
                fh = tar.extractfile(member)
                content = fh.read(member.size + 1) if fh is not None else b""
                if len(content) != member.size:
                    raise ServerError(400, "bad_tar", f"{member.name}: truncated in the tar")
                if name in files:
                    raise ServerError(400, "bad_tar", f"{member.name}: {name} twice in the tar")
                files[name] = content
    except (tarfile.TarError, EOFError, OSError) as err:
        raise ServerError(400, "bad_tar", f"not a readable tar ({type(err).__name__}: {err})") from err
    missing = sorted(set(FILES) - set(files))
    if missing:
        raise ServerError(400, "bad_tar", f"the tar lacks {missing} (a bundle holds {list(FILES)})")
    return files


def tar_member_name(member: tarfile.TarInfo) -> str | None:
    """The bundle file a member is (None: the one directory holding them); raises ServerError for anything else."""
    path = PurePosixPath(member.name)
    if member.name.startswith("/") or ".." in path.parts or len(path.parts) > 2:
        raise ServerError(400, "bad_tar", f"{member.name!r:.100}: an absolute path, '..' or nested too deep")
    if member.isdir():
        if len(path.parts) == 1:
            return None
        raise ServerError(400, "bad_tar", f"{member.name!r:.100}: a directory inside the bundle")
    if not member.isreg():
        raise ServerError(400, "bad_tar", f"{member.name!r:.100}: a link or special file (only regular files)")
    if path.name not in ALL_FILES:
        raise ServerError(400, "bad_tar", f"{member.name!r:.100}: not one of the bundle's files {list(ALL_FILES)}")
    return path.name
