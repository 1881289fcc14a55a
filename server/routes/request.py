"""What every route reads of a request: the app's state (settings, registry, service), the bearer token, and a JSON
body through the one size- and time-limited reader."""

from __future__ import annotations

import hmac
from typing import TypeVar, cast

from fastapi import Request
from pydantic import BaseModel

from server.bodies import parse_object, read_body, validated
from server.errors import ServerError
from server.registry import Registry
from server.service import RobotService
from server.settings import ServerSettings

Schema = TypeVar("Schema", bound=BaseModel)


def settings(request: Request) -> ServerSettings:
    return request.app.state.settings


def registry(request: Request) -> Registry:
    return request.app.state.registry


def service(request: Request) -> RobotService:
    return request.app.state.service


def authorize(request: Request, why: str = "this call changes state") -> None:
    token = settings(request).token
    if token is None:
        return
    header = request.headers.get("authorization", "")
    if not header.startswith("Bearer "):
        raise ServerError(401, "unauthorized", f"{why}: send 'Authorization: Bearer <token>'")
    if not hmac.compare_digest(header[7:].encode(), token.encode()):
        raise ServerError(401, "unauthorized", "wrong bearer token")


def authorize_read(request: Request) -> None:
    """--reads robots protects what the robots do: the operator page's live feed needs the token too."""
    if settings(request).reads == "robots":
        authorize(request, "this server's reads are protected (--reads robots)")


async def json_body(request: Request, schema: type[Schema], required: bool = True) -> Schema:
    """The body validated against `schema`; an empty body, where it is optional, is the schema's defaults."""
    body = await read_body(request, settings(request).max_body_bytes, settings(request).body_timeout_s)
    if not body and not required:
        return schema()
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith("application/json"):
        raise ServerError(415, "unsupported_media_type", f"send application/json, not {ctype or 'nothing'!r}")
    return cast(Schema, validated(schema, parse_object(body)))
