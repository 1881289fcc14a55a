"""What the readers share: the byte budget of what a file may unpack to, and the one conversion of a parser's own
exceptions (h5py's KeyError or RuntimeError from a corrupt heap, zlib's error, ...) into an InputError naming the
file, so that no reader failure surfaces as anything else."""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator

from dmil_deploy.settings import InputError


class Budget:
    """The bytes a file's arrays may still unpack to (None: no limit, a local file of the user's own). Each array
    is counted at the size it is read at, before it is read."""

    def __init__(self, limit: int | None, where: str) -> None:
        self.limit, self.left, self.where = limit, limit, where

    def take(self, nbytes: int | float, what: str) -> None:
        if self.left is None:
            return
        self.left -= nbytes
        if self.left < 0:
            raise InputError("too_large", f"{self.where}: {what} unpacks to more than the limit of {self.limit} bytes")


@contextlib.contextmanager
def failures_as(code: str, where: str) -> Iterator[None]:
    """Anything a parser raises on corrupt bytes becomes InputError(code) naming the file; our own InputErrors pass
    as they are. Broad on purpose: a native parser of untrusted bytes raises whatever its bindings map an error to."""
    try:
        yield
    except InputError:
        raise
    except Exception as err:
        detail = f"{where}: cannot be read: corrupt, or not of this format ({type(err).__name__}: {err})"
        raise InputError(code, detail) from err


def natural_key(name: str) -> list:
    """Sort key that orders the numbers inside names by value: demo_2 before demo_10."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]
