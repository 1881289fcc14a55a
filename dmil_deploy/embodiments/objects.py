"""The objects of a scene that an observation slot reads: each a name, the slot's dimensions that read it, and their
physical range (a joint's limits). What meta-training's randomisation of untouched objects needs
(data/untouched.py: a demonstration's readings of an object it does not touch are drawn from elsewhere in the data,
or from this range); docs/embodiments.md#scene-objects."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

OBJECT_FIELDS = {"name", "dims", "low", "high", "about"}


@dataclass(frozen=True)
class SceneObject:
    """One object read by slot `slot`: its dimensions `dims` (indices within the slot) and their range."""

    name: str
    slot: str
    dims: tuple[int, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]

    def to_dict(self) -> dict[str, Any]:
        """The slot's `objects` entry in a file."""
        return {"name": self.name, "dims": list(self.dims), "low": list(self.low), "high": list(self.high)}


def objects_from(value: Any, key: str, dim: int, fail) -> tuple[SceneObject, ...]:
    """A slot's `objects` list, checked: names distinct, dimensions inside the slot and in one object at most, each
    range a finite low below or at its high (`fail(message)` makes the error to raise)."""
    where = f"observation slot {key!r}: 'objects'"
    if not isinstance(value, list) or not value:
        raise fail(f'{where} must be a non-empty list of {{"name", "dims", "low", "high"}}')
    out, taken = [], set()
    for i, entry in enumerate(value):
        if not isinstance(entry, dict):
            raise fail(f"{where}[{i}] must be an object")
        unknown = sorted(set(entry) - OBJECT_FIELDS)
        if unknown:
            raise fail(f"{where}[{i}]: unknown field(s) {unknown}; an object's fields are {sorted(OBJECT_FIELDS)}")
        name, dims = entry.get("name"), entry.get("dims")
        if not isinstance(name, str) or not name or name in {o.name for o in out}:
            raise fail(f"{where}[{i}]: 'name' must be a non-empty name, once per slot")
        if not isinstance(dims, list) or not dims or not all(type(d) is int and 0 <= d < dim for d in dims):
            raise fail(f"{where} {name!r}: 'dims' must list the slot's dimensions that read it, each in [0, {dim - 1}]")
        if taken & set(dims) or len(set(dims)) != len(dims):
            raise fail(f"{where} {name!r}: a dimension belongs to one object only")
        taken |= set(dims)
        low, high = (_numbers(entry.get(f), len(dims), f"{where} {name!r}: {f!r}", fail) for f in ("low", "high"))
        if any(lo > hi for lo, hi in zip(low, high, strict=True)):
            raise fail(f"{where} {name!r}: each 'low' must be at most its 'high'")
        out.append(SceneObject(name, key, tuple(dims), low, high))
    return tuple(out)


def _numbers(value: Any, n: int, where: str, fail) -> tuple[float, ...]:
    ok = isinstance(value, list) and len(value) == n
    if not ok or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value):
        raise fail(f"{where} must be {n} finite numbers, one per dimension in 'dims'")
    return tuple(float(v) for v in value)
