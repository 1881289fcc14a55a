"""The registry of embodiments this process knows (the built-in files and any a user's file registered), how a
reference to one is resolved, and the checks of a bundle's spec or a robot against them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dmil_deploy.embodiments.embodiment import Embodiment
from dmil_deploy.embodiments.files import EmbodimentFileError, embodiment_from_dict, load_embodiment

BUILTIN = Path(__file__).resolve().parent / "builtin"
# The registry: this package's embodiments (one file each in builtin/), and any a process registers from a user's
# file (`register`). Which simulator has which: envs/registry.py.
EMBODIMENTS = {e.name: e for e in map(load_embodiment, sorted(BUILTIN.glob("*.json")))}
SAWYER_METAWORLD = EMBODIMENTS["sawyer-metaworld"]
PANDA_ROBOSUITE = EMBODIMENTS["panda-robosuite"]
FRANKA_KITCHEN = EMBODIMENTS["franka-kitchen"]
POINT_MASS = EMBODIMENTS["point-mass-synthetic"]


def register(emb: Embodiment) -> Embodiment:
    """Add a user's embodiment to this process's registry, so bundles naming it are checked against it. A name
    registered already must come with the same definition."""
    known = EMBODIMENTS.get(emb.name)
    if known is not None and known != emb:
        what = "a built-in embodiment" if (BUILTIN / f"{emb.name}.json").is_file() else "registered already"
        raise EmbodimentFileError(f"embodiment {emb.name!r} is {what}, with another definition; give yours a new name")
    EMBODIMENTS[emb.name] = emb
    return emb


def resolve_embodiment(ref: str, base: str | Path | None = None) -> Embodiment:
    """An embodiment named by `ref`: the path of an embodiment file (relative to `base`, if given and the path is
    relative), or the key or name of a registered one ("panda-robosuite/4", "panda-robosuite")."""
    path = Path(ref)
    if base is not None and not path.is_absolute():
        path = Path(base) / path
    if ref.endswith(".json") or path.is_file():
        return load_embodiment(path)
    name, version = parse_key(ref)
    emb = EMBODIMENTS.get(name)
    if emb is None:
        known = ", ".join(sorted(e.key for e in EMBODIMENTS.values()))
        raise EmbodimentFileError(
            f"embodiment {ref!r} is neither an embodiment file nor a known embodiment ({known}); describe your robot "
            "in a file (docs/embodiments.md) and give its path"
        )
    if "/" in ref and version != emb.version:
        raise EmbodimentFileError(f"embodiment {ref!r}: this package's {name} is {emb.key}")
    return emb


def recorded_embodiment(extra: dict[str, Any]) -> Embodiment | None:
    """The embodiment a checkpoint's provenance records: its definition (written since embodiments are files), else
    a registered embodiment of the recorded key; None when it records none."""
    if extra.get("embodiment_definition"):
        return embodiment_from_dict(extra["embodiment_definition"], "the checkpoint's embodiment")
    key = extra.get("embodiment")
    if not key:
        return None
    name, version = parse_key(key)
    emb = EMBODIMENTS.get(name)
    if emb is None or emb.version != version:
        raise EmbodimentFileError(
            f"the data was collected for embodiment {key!r}, which this process does not know: give its file "
            "(--embodiment FILE)"
        )
    return emb


class EmbodimentMismatch(ValueError):
    """Observations laid out for one embodiment version offered to a model or robot expecting another."""


def parse_key(key: str) -> tuple[str, int]:
    """ "panda-robosuite/4" -> ("panda-robosuite", 4); a name without a version is version 1."""
    name, _, version = str(key).partition("/")
    if version and not version.isdigit():
        raise EmbodimentMismatch(f"embodiment {key!r}: the version after '/' must be a number")
    return name, int(version or 1)


def _layout(obs_keys) -> list[tuple[str, int]]:
    return [(k["key"], int(k["dim"])) if isinstance(k, dict) else (k[0], int(k[1])) for k in obs_keys]


def check_spec(spec: dict, ours: Embodiment | None = None) -> None:
    """A spec naming a registered embodiment (or `ours`) must name its current version and carry its layout
    (EmbodimentMismatch names both). Specs of robots this process has no file of (generic, a user's own that no
    `register` call added) are not checked."""
    name, version = parse_key(spec.get("embodiment", "generic"))
    if ours is not None and ours.name != name:
        raise EmbodimentMismatch(f"the bundle is for {name}/{version}, not for {ours.key}")
    ours = ours or EMBODIMENTS.get(name)
    if ours is None:
        return
    theirs = _layout(spec.get("obs_keys") or [])
    if version != ours.version:
        raise EmbodimentMismatch(
            f"made for {name}/{version} ({sum(d for _, d in theirs)}-d observation), but this package's {name} is "
            f"{ours.key} ({ours.obs_dim}-d: {', '.join(k for k, _ in ours.obs_keys)}): the observations differ; "
            f"train on demonstrations collected for {ours.key}"
        )
    if theirs != list(ours.obs_keys):
        pairs = enumerate(zip(theirs, ours.obs_keys, strict=False))
        diff = next((i for i, (a, b) in pairs if a != b), min(len(theirs), len(ours.obs_keys)))
        raise EmbodimentMismatch(
            f"names {ours.key} but its obs_keys disagree with that version's from slot {diff} "
            f"({theirs[diff : diff + 2]} against {list(ours.obs_keys[diff : diff + 2])})"
        )


def check_robot(spec: dict, expected: str) -> None:
    """The robot produces observations for embodiment `expected` (name/version): refuse a spec naming another."""
    served, produced = parse_key(spec.get("embodiment", "generic")), parse_key(expected)
    if served != produced:
        raise EmbodimentMismatch(
            f"the server's model is for {served[0]}/{served[1]}, but this robot produces {produced[0]}/{produced[1]} "
            "observations"
        )


