"""A config field with what describes it: `option(default, help, ...)` is a dataclass field whose metadata holds its
help text and, for the fields of a command's options, an environment variable, choices or `positional`. The
configs of every stage declare their fields with it; the command line (`cli_args`) reads the metadata, and the
configs know nothing of the command line. Standard library only."""

from __future__ import annotations

import dataclasses
from typing import Any


def option(default: Any = dataclasses.MISSING, help: str = "", *, factory: Any = dataclasses.MISSING, **meta: Any):
    """A dataclass field with its metadata: help, and optionally env (a variable read when the flag is not given),
    choices, positional (an argument, not a --flag) and, for a list, commas=False (values separated by spaces
    only: task names may hold commas)."""
    return dataclasses.field(default=default, default_factory=factory, metadata={"help": help, **meta})
