"""The one command-line mechanism of `dmil`, `dmil-server` and `dmil-sim`: a command's options are the fields of a
typed dataclass, with their `--help` text, choices and environment variable in the field's metadata
(`options.option`), parsed by the standard library's argparse.

- one `--flag-name` per field; a nested dataclass's fields get its name as prefix (`--adapt-steps`); a bool takes
  `--x` / `--no-x`;
- a list takes space-separated values (`--shots 1 3`, or the flag repeated); a comma-separated value is still
  split, with a deprecation warning;
- a field with an `env` variable reads it when its flag is not given (a list: comma-separated);
- `given()` returns only what was given (a flag or its variable), so that a config can refuse an explicit value
  that contradicts another one while defaults and presets give way (`TrainConfig` and the variants).

Why not tyro or draccus (both well kept): neither tells a given value from a default, which the rule above needs;
nested options would become `--adapt.steps`, so every existing flag would need an alias; and `dmil-sim` runs on the
robot computer, whose `client` extra is numpy and zenoh only. This module needs nothing beyond the standard library.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import types
import typing
import warnings
from typing import Any

TRUE, FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off", "")


def _kind(hint: Any) -> tuple[Any, bool]:
    """(the element type, whether it is a list) of a field's type, `X | None` unwrapped."""
    args = typing.get_args(hint)
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        hint = next(a for a in args if a is not type(None))
        args = typing.get_args(hint)
    if typing.get_origin(hint) in (list, tuple):
        return args[0], True
    return hint, False


def _convert(kind: Any, text: str, name: str) -> Any:
    if kind is bool:
        low = text.strip().lower()
        if low not in TRUE + FALSE:
            raise ValueError(f"{name}: expected true or false, not {text!r}")
        return low in TRUE
    try:
        return kind(text)
    except ValueError as err:
        raise ValueError(f"{name}: {err}") from None


class _ListAction(argparse.Action):
    """Space-separated values, extended on each repetition of the flag; comma-separated ones split, deprecated."""

    def __init__(self, *args: Any, kind: Any = str, commas: bool = True, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.kind, self.commas = kind, commas

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        items = []
        for value in values:
            if not self.commas:  # a value may hold commas itself (a Kitchen task: "microwave,kettle,...")
                items.append(value.strip())
                continue
            if "," in value:
                warnings.warn(
                    f"{option_string} {value}: comma-separated values are deprecated; separate them with spaces",
                    FutureWarning,
                    stacklevel=2,
                )
            items += [v.strip() for v in value.split(",") if v.strip()]
        try:
            converted = [_convert(self.kind, v, option_string or self.dest) for v in items]
        except ValueError as err:
            raise argparse.ArgumentError(self, str(err)) from None
        setattr(namespace, self.dest, (getattr(namespace, self.dest, None) or []) + converted)


def list_argument(parser, *flags: str, kind: Any = str, help: str = "", commas: bool = True, **kwargs: Any) -> None:
    """A list-valued argument outside a dataclass, with the same rules (commas=False: values are separated by
    spaces only, as task names may hold commas)."""
    parser.add_argument(
        *flags, nargs="+", action=_ListAction, kind=kind, commas=commas, default=None, help=help, **kwargs
    )


def add_options(
    parser: argparse.ArgumentParser,
    cls: type,
    prefix: str = "",
    skip: tuple[str, ...] = (),
    title: str | None = None,
    defaults: Any = None,
) -> None:
    """One argument per field of `cls` (nested dataclasses flattened with a prefix). Every argparse default is None
    (so `given` can tell what was given); the help shows the default (from `defaults`, an instance, when given)
    and the variable."""
    hints = typing.get_type_hints(cls)
    doc = " ".join((cls.__doc__ or cls.__name__).split()).split(". ")[0].rstrip(".")
    group = parser.add_argument_group(title or f"{cls.__name__}: {doc}")
    for f in dataclasses.fields(cls):
        kind, is_list = _kind(hints[f.name])
        if f.name in skip:
            continue
        default = _default(f) if defaults is None else getattr(defaults, f.name)
        if dataclasses.is_dataclass(kind):
            title = f"--{prefix}{f.name}-*: {f.metadata['help']}" if f.metadata.get("help") else None
            add_options(parser, kind, prefix=f"{prefix}{f.name}-", title=title, defaults=default)
        else:
            _add_field(group, f, kind, is_list, prefix, default)


def _default(f: dataclasses.Field) -> Any:
    """The field's default; MISSING for a field without one (a required option)."""
    if f.default is not dataclasses.MISSING or f.default_factory is dataclasses.MISSING:
        return f.default
    return f.default_factory()


def _help(f: dataclasses.Field, default: Any, is_list: bool = False) -> str:
    shown = (" ".join(map(str, default)) or "none") if isinstance(default, list | tuple) else default
    text = f.metadata.get("help", "")
    env = f.metadata.get("env")
    # the flag takes its values separated by spaces, the variable (one string) separated by commas: say both
    variable = f" (env {env}{', comma-separated' if is_list else ''})" if env else ""
    if default is dataclasses.MISSING:
        return text + variable
    if default is not None:  # None: the help says what leaving it out means
        text += f" (default: {shown})"
    return text + variable


def _add_field(group, f: dataclasses.Field, kind: Any, is_list: bool, prefix: str, default: Any) -> None:
    meta, dest, text = f.metadata, f"{prefix}{f.name}".replace("-", "_"), _help(f, default, is_list)
    choices = meta.get("choices")
    if meta.get("positional"):
        group.add_argument(dest, type=kind, choices=choices, help=text)
        return
    names = [f"--{prefix}{f.name}".replace("_", "-")]
    need = {"required": default is dataclasses.MISSING}
    if is_list:
        list_argument(group, *names, kind=kind, help=text, dest=dest, commas=meta.get("commas", True), **need)
    elif kind is bool:
        group.add_argument(*names, dest=dest, action=argparse.BooleanOptionalAction, default=None, help=text)
    else:
        metavar = None if choices else kind.__name__.upper()
        group.add_argument(
            *names, dest=dest, type=kind, default=None, choices=choices, metavar=metavar, help=text, **need
        )


def _from_env(variable: str, kind: Any, is_list: bool) -> Any:
    raw = os.environ[variable]
    if is_list:
        return [_convert(kind, v, variable) for v in raw.split(",") if v.strip()]
    return _convert(kind, raw, variable)


def given(cls: type, args: argparse.Namespace, prefix: str = "") -> dict[str, Any]:
    """The fields given on the command line or by their environment variable; nested dataclasses as dicts."""
    out: dict[str, Any] = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kind, is_list = _kind(hints[f.name])
        if dataclasses.is_dataclass(kind):
            out[f.name] = given(kind, args, prefix=f"{prefix}{f.name}_")
            continue
        value = getattr(args, prefix + f.name, None)
        env = f.metadata.get("env")
        if value is None and env and os.environ.get(env) is not None:
            raw = os.environ[env]
            value = (
                [_convert(kind, v, env) for v in raw.split(",") if v.strip()] if is_list else _convert(kind, raw, env)
            )
        if value is not None:
            out[f.name] = value
    return out


def build(cls: type, args: argparse.Namespace, **fixed: Any):
    """An instance of `cls` from what was given (the rest at their defaults), with `fixed` values on top."""
    return cls(**{**given(cls, args), **fixed})
