"""Request bodies: one reader (a size limit, declared or counted, an idle timeout between chunks, and, through the
BodyDeadline middleware, a deadline for the whole body), a bounded
JSON parser, the schemas that validate each body (they are also what the OpenAPI document shows), and the
multipart parser. Every failure is a ServerError with a 4xx status and a specific code.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any, Literal

from fastapi import Request
from pydantic import BaseModel, ConfigDict, ValidationError
from starlette.datastructures import Headers
from starlette.formparsers import MultiPartException, MultiPartParser

from dmil_deploy.settings import AdaptSettings, InputError
from server.errors import ServerError, bad

MAX_NUMBER_CHARS = 100  # a JSON number literal longer than this is refused (no robot sends one)


# ---------------------------------------------------------------------------------------------- reading


def declared_length(request: Request) -> int | None:
    declared = request.headers.get("content-length")
    if declared is None:
        return None
    if not declared.isascii() or not declared.isdigit() or len(declared) > 18:
        raise ServerError(400, "bad_request", f"Content-Length {declared!r:.40} is not a byte count")
    return int(declared)


def too_large(limit: int, size: str) -> ServerError:
    return ServerError(413, "too_large", f"{size} exceeds the limit of {limit} bytes (--max-body-mb)")


async def read_body(request: Request, limit: int, idle_timeout: float) -> bytes:
    """The request body, at most `limit` bytes whether its length is declared or it is chunked, with at most
    `idle_timeout` seconds between chunks (and the whole of it within BodyDeadline's bound). An over-long declared
    length is refused before any of it is read (the connection then closes)."""
    declared = declared_length(request)
    if declared is not None and declared > limit:
        raise too_large(limit, f"the declared body of {declared} bytes")
    chunks, size = [], 0
    stream = request.stream().__aiter__()
    while True:
        try:
            chunk = await asyncio.wait_for(stream.__anext__(), idle_timeout)
        except StopAsyncIteration:
            break
        except TimeoutError:
            expected = f" of the {declared} declared" if declared is not None else ""
            raise ServerError(
                408, "body_timeout", f"received {size} bytes{expected}, then nothing for {idle_timeout:g} s"
            ) from None
        size += len(chunk)
        if size > limit:
            raise too_large(limit, "the request body")
        chunks.append(chunk)
    body = b"".join(chunks)
    if declared is not None and len(body) != declared:
        raise ServerError(400, "truncated", f"body has {len(body)} of the {declared} bytes declared")
    return body


def has_body(headers: list[tuple[bytes, bytes]]) -> bool:
    """Whether a request announces a body (a non-zero Content-Length, or a Transfer-Encoding)."""
    return any(k == b"transfer-encoding" or (k == b"content-length" and v.strip() != b"0") for k, v in headers)


class BodyDeadline:
    """ASGI middleware bounding the time of a request's whole body: it must have arrived `max_s` seconds after the
    request's head, or the app's next read of it raises a 408 `body_too_slow`. The reader's idle timeout alone lets a
    client trickle a byte per timeout and hold a request for hours. Once the body has ended, reads (of a disconnect)
    pass through unbounded."""

    def __init__(self, app, max_s: float) -> None:
        self.app, self.max_s = app, max_s

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http" or not has_body(scope["headers"]):
            await self.app(scope, receive, send)
            return
        loop = asyncio.get_running_loop()
        deadline, received, ended = loop.time() + self.max_s, 0, False

        async def bounded() -> dict:
            nonlocal received, ended
            if ended:
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), deadline - loop.time())
            except TimeoutError:
                raise self.too_slow(received) from None
            received += len(message.get("body", b""))
            ended = message["type"] != "http.request" or not message.get("more_body", False)
            return message

        await self.app(scope, bounded, send)

    def too_slow(self, received: int) -> ServerError:
        limit = f"{self.max_s:g} s, the most a body may take (--body-deadline-s)"
        return ServerError(408, "body_too_slow", f"received {received} bytes of the body in {limit}")


class DrainUnreadBody:
    """ASGI middleware for a response sent before its request's body was read (a declared length over the limit,
    a 401 to an upload, a stalled body): the response says `Connection: close`, and the rest of the body is read and
    discarded (at most `max_bytes`, for at most `max_s` seconds) before the response ends and the connection
    closes. Closing a socket with unread bytes makes the kernel send a reset, and a client still writing its body
    would see that reset instead of the answer."""

    def __init__(self, app, max_bytes: int, max_s: float) -> None:
        self.app, self.max_bytes, self.max_s = app, max_bytes, max_s

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http" or not has_body(scope["headers"]):
            await self.app(scope, receive, send)
            return
        unread = True

        async def tracked() -> dict:
            nonlocal unread
            message = await receive()
            unread = message["type"] == "http.request" and message.get("more_body", False)
            return message

        async def early(message: dict) -> None:
            if unread and message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), (b"connection", b"close")]}
            elif unread and message["type"] == "http.response.body" and not message.get("more_body", False):
                await send({**message, "more_body": True})  # the whole answer, readable at once
                await self.drain(tracked)
                message = {"type": "http.response.body", "body": b"", "more_body": False}  # then uvicorn closes
            await send(message)

        await self.app(scope, tracked, early)

    async def drain(self, receive) -> None:
        """Read and drop the body's rest until it ends, the client goes, or a bound is reached."""
        loop = asyncio.get_running_loop()
        deadline, left = loop.time() + self.max_s, self.max_bytes
        while left > 0 and loop.time() < deadline:
            try:
                message = await asyncio.wait_for(receive(), deadline - loop.time())
            except TimeoutError:
                return
            if message["type"] != "http.request" or not message.get("more_body", False):
                return
            left -= len(message.get("body", b""))


async def parse_multipart(request: Request, body: bytes, limit: int):
    async def stream():
        yield body

    try:
        return await MultiPartParser(Headers(scope=request.scope), stream(), max_part_size=limit).parse()
    except (MultiPartException, ValueError, KeyError) as err:
        raise ServerError(422, "bad_multipart", f"the multipart body cannot be parsed ({err})") from err


# ---------------------------------------------------------------------------------------------- schemas


class Body(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class RegisterBody(Body):
    """PUT /robots/{id} (the body is optional when one model is loaded). `rebind`: a registered robot is served the
    base of the bundle its model name serves now (docs/protocol.md, "Model repository")."""

    model: str | None = None
    rebind: bool = False


class LoadParameters(Body):
    path: str | None = None  # under --bundle-dir; none given: the model's name


class LoadBody(Body):
    """POST /v2/repository/models/{name}/load as application/json (else the bundle as an application/x-tar body)."""

    parameters: LoadParameters = LoadParameters()


class UnloadParameters(Body):
    force: bool = False  # stop (hold) the robots bound to it first, instead of refusing


class UnloadBody(Body):
    """POST /v2/repository/models/{name}/unload."""

    parameters: UnloadParameters = UnloadParameters()


class IndexBody(Body):
    """POST /v2/repository/index: `ready`, only the models that serve."""

    ready: bool = False


class RollbackBody(Body):
    """POST /robots/{id}/rollback: the version to serve (0 = the base hierarchy)."""

    version: int


class RecordBody(Body):
    """POST /robots/{id}/record: record the robot's acts or not (on: also arms a recorder that stopped)."""

    on: bool


class SettingsBody(Body):
    """Adaptation settings, all optional (the bundle's defaults otherwise); bounds as in AdaptSettings."""

    steps: int | None = None
    lr: float | None = None
    seed: int | None = None
    levels: Literal["both", "high", "low"] | None = None
    clip_actions: bool | None = None
    generate: int | None = None  # demonstrations generated from each one posted (embodiments declaring frames)
    retrieve: int | None = None  # training segments retrieved per demonstration (a bundle with a retrieval index)
    retrieve_weight: float | None = None
    window: int | None = None  # adapt on windows of this many steps, not whole demonstrations
    lookup: Literal["step", "episode"] | None = None  # a future-conditioned bundle: where its condition comes from


class DemoBody(Body):
    observations: list[list[float]]
    actions: list[list[float]]


class AdaptBody(Body):
    """POST /adapt as application/json."""

    robot_id: str
    model: str | None = None
    demonstrations: list[DemoBody] | None = None
    settings: SettingsBody | None = None


class ErrorBody(BaseModel):
    """Every error answer: `error`, a code (docs/protocol.md lists them by status), and `detail`, what is wrong."""

    error: str
    detail: str


ERROR_STATUSES = {
    400: "truncated: the body is shorter than its Content-Length; bad_request: a Content-Length that is no byte count; "
    "bad_bundle, bad_tar: a bundle that is refused (the detail names the file and what is wrong)",
    401: "unauthorized: missing or wrong bearer token",
    404: "unknown_model, unknown_robot, unknown_version, bundle_not_found",
    408: "body_timeout: the body stalled (no byte for --body-timeout-s); body_too_slow: the whole body took longer "
    "than --body-deadline-s",
    409: "adapting, bound_to_other_model, robot_failed, version_unreadable, owned_elsewhere, model_in_use, "
    "model_unloaded, no_bundle_dir",
    413: "too_large: a body (declared or counted) or an upload's unpacked contents over --max-body-mb",
    415: "unsupported_media_type: neither JSON nor multipart, or an upload neither .npz, .hdf5 nor .parquet",
    422: "a body, field, robot id or demonstration that is not valid (the detail names it)",
    500: "adaptation_failed, internal: an unexpected failure (logged; the previous version keeps serving)",
    503: "no_router: a server in client mode has lost its Zenoh router, and the robot is new to it",
}
BODY_ERRORS = (400, 408, 413, 415, 422)  # what reading and parsing a request body can answer


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """A route's `responses=`: each error status it answers, with the {error, detail} body."""
    return {status: {"model": ErrorBody, "description": ERROR_STATUSES[status]} for status in sorted(set(statuses))}


ADAPT_MULTIPART_SCHEMA = {
    "type": "object",
    "required": ["robot_id", "file"],
    "properties": {
        "robot_id": {"type": "string"},
        "model": {"type": "string"},
        "settings": {"type": "string", "description": "JSON object: SettingsBody"},
        "file": {
            "type": "string",
            "format": "binary",
            "description": ".npz (observations/actions, with episode_ends for several), robomimic .hdf5/.h5, "
            "or a LeRobot episode .parquet",
        },
    },
}


def parse_json(body: bytes) -> Any:
    """json.loads with bounds: number literals of at most MAX_NUMBER_CHARS characters, nesting within Python's
    recursion limit. NaN and Infinity literals parse (as in Python), so demos holding them get `non_finite`."""

    def number(text: str, kind: type) -> Any:
        if len(text) > MAX_NUMBER_CHARS:
            raise ValueError(f"a number literal of {len(text)} characters (at most {MAX_NUMBER_CHARS})")
        return kind(text)

    try:
        return json.loads(body, parse_int=lambda t: number(t, int), parse_float=lambda t: number(t, float))
    except RecursionError:
        raise bad("bad_json", "the JSON is nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as err:  # JSONDecodeError is a ValueError
        raise bad("bad_json", f"the body is not valid JSON ({err})") from None


def parse_object(body: bytes) -> dict[str, Any]:
    """`parse_json`, refusing anything but a JSON object."""
    data = parse_json(body)
    if not isinstance(data, dict):
        raise bad("bad_json", "the body must be a JSON object")
    return data


def validated(schema: type[BaseModel], data: Any, code: str = "bad_request") -> BaseModel:
    """`schema` validated from parsed JSON; the first error becomes a 422 {code, detail}."""
    try:
        return schema.model_validate(data)
    except ValidationError as err:
        first = err.errors(include_url=False, include_input=False)[0]
        where = ".".join(str(p) for p in first["loc"]) or "the body"
        loc0 = first["loc"][0] if first["loc"] else None
        code = {"settings": "bad_settings", "demonstrations": "bad_shape"}.get(loc0, code)
        more = f" ({err.error_count()} errors)" if err.error_count() > 1 else ""
        raise bad(code, f"{where}: {first['msg']}{more}") from None


def adapt_settings(raw: Any) -> AdaptSettings:
    """Adaptation settings from a JSON object (or, in a multipart form, its text), with the one validation."""
    if raw is None:
        return AdaptSettings()
    if isinstance(raw, str):
        raw = parse_json(raw.encode())
    if not isinstance(raw, dict | SettingsBody):
        fields = ", ".join(SettingsBody.model_fields)
        raise bad("bad_settings", f"settings must be an object with optional {fields}")
    body = raw if isinstance(raw, SettingsBody) else validated(SettingsBody, raw, "bad_settings")
    try:
        return AdaptSettings(**body.model_dump()).check()
    except InputError as err:
        raise bad(err.code, err.detail) from err


def body_schema(schema: type, multipart: dict | None = None) -> dict:
    """`openapi_extra` documenting a body that the handler reads itself (size- and time-limited)."""
    content: dict[str, Any] = {"application/json": {"schema": {"$ref": f"#/components/schemas/{schema.__name__}"}}}
    if multipart:
        content["multipart/form-data"] = {"schema": multipart}
    return {"requestBody": {"required": True, "content": content}}
