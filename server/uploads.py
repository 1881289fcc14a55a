"""Demonstrations from a request: JSON, or an uploaded file (.npz, robomimic .hdf5, LeRobot .parquet) read by the
format's one reader (dmil_deploy/data/readers/, which `dmil import` uses too) in a process of its own; and
POST /adapt's two body forms, parsed into (robot, model, demos, settings).

Every failure is a ServerError with a 4xx status and a specific code (the readers' InputError, naming the file),
except a reader that died or hung on the file (500 adaptation_failed); a reader allocates within the body limit.
"""

from __future__ import annotations

from typing import Any

from fastapi import Request
from starlette.datastructures import UploadFile

from dmil_deploy.data.demos import Demo
from dmil_deploy.data.readers import upload_format
from dmil_deploy.deploy.adaptation import as_demo
from dmil_deploy.settings import InputError
from server.bodies import AdaptBody, DemoBody, adapt_settings, parse_multipart, parse_object, read_body, validated
from server.errors import ServerError, bad
from server.registry import Registry

UPLOAD_STATUS = {"too_large": 413, "unsupported_media_type": 415}  # a reader's InputError code -> the status


# ---------------------------------------------------------------------------------------------- demonstrations


def demos_from_json(items: list[DemoBody] | None) -> list[Demo]:
    if items is None:
        raise bad("empty", "'demonstrations' is required (a list of {observations, actions})")
    if not items:
        raise bad("empty", "'demonstrations' must be a non-empty list of {observations, actions}")
    return [_demo(item.observations, item.actions, f"demonstration {i}") for i, item in enumerate(items)]


def _demo(obs: Any, act: Any, where: str) -> Demo:
    try:
        return as_demo(obs, act, where)
    except InputError as err:
        raise bad(err.code, err.detail) from err


async def demos_from_upload(
    request: Request, reg: Registry, robot_id: str, model: str | None, upload: UploadFile, limit: int
) -> list[Demo]:
    """An uploaded file's demonstrations, read by its format's reader (picked by the file name's extension) in the
    reader process (server/reader_pool.py), within `limit` bytes unpacked; an .hdf5 or .parquet holds the model's
    slots by name."""
    filename = upload.filename or ""
    try:
        slots = [] if upload_format(filename) == "npz" else model_slots(reg, robot_id, model)
        return await request.app.state.adaptations.readers.read(await upload.read(), filename, slots, limit)
    except InputError as err:
        raise upload_error(err) from err


def model_slots(reg: Registry, robot_id: str, model: str | None) -> list[tuple[str, int]]:
    """(name, dim) of each observation slot of the model the robot adapts, in order: the name an .hdf5 or .parquet
    upload holds it under, its embodiment's `source_key` where it has one, else the slot's key."""
    slots = reg.models[reg.model_for(robot_id, model)].spec["obs_keys"]
    return [(k.get("source_key", k["key"]), int(k["dim"])) for k in slots]


def upload_error(err: InputError) -> ServerError:
    """A reader's InputError as the answer: 413 for a file that unpacks past the limit, 415 for a format this
    server cannot read, 422 for the rest."""
    return ServerError(UPLOAD_STATUS.get(err.code, 422), err.code, err.detail)


# ---------------------------------------------------------------------------------------------- POST /adapt


async def parse_adapt_request(request: Request, reg: Registry, limit: int, idle_timeout: float):
    """(robot_id, model or None, demos, AdaptSettings) from a JSON body or a multipart upload."""
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith(("application/json", "multipart/form-data")):
        raise ServerError(
            415,
            "unsupported_media_type",
            f"POST /adapt takes application/json or multipart/form-data, not {ctype or 'nothing'!r}",
        )
    body = await read_body(request, limit, idle_timeout)
    if ctype.startswith("application/json"):
        data = parse_object(body)
        if not isinstance(data.get("robot_id"), str):
            raise ServerError(422, "bad_request", "'robot_id' (a string) is required")
        parsed = validated(AdaptBody, data)
        return parsed.robot_id, parsed.model, demos_from_json(parsed.demonstrations), adapt_settings(parsed.settings)
    form = await parse_multipart(request, body, limit)
    robot_id, upload, model = form.get("robot_id"), form.get("file"), form.get("model")
    if not isinstance(robot_id, str):
        raise ServerError(422, "bad_request", "form field 'robot_id' is required")
    if model is not None and not isinstance(model, str):
        raise ServerError(422, "bad_request", "form field 'model' must be text")
    if upload is None or isinstance(upload, str):
        raise ServerError(422, "empty", "form field 'file' (an .npz, .hdf5 or .parquet upload) is required")
    settings_field = form.get("settings")
    if settings_field is not None and not isinstance(settings_field, str):
        raise ServerError(422, "bad_settings", "form field 'settings' must be JSON text")
    opts = adapt_settings(settings_field)
    return robot_id, model, await demos_from_upload(request, reg, robot_id, model, upload, limit), opts
