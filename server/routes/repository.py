"""The model repository, KServe v2's and Triton's model repository extension (docs/protocol.md, "Model
repository"): load a bundle under a name (a directory under --bundle-dir, or the bundle uploaded as a tar), unload
a name, list them. Every route needs the bearer token; the work runs off the event loop (server/repository.py)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from server.bodies import BODY_ERRORS, IndexBody, LoadBody, UnloadBody, body_schema, error_responses, read_body
from server.repository import ModelRepository
from server.routes.request import authorize, json_body, settings
from server.service import in_thread

TAR_TYPES = ("application/x-tar", "application/tar", "application/gzip", "application/x-gtar")
LOAD_BODY = body_schema(LoadBody)
LOAD_BODY["requestBody"]["required"] = False
LOAD_BODY["requestBody"]["content"]["application/x-tar"] = {"schema": {"type": "string", "format": "binary"}}

router = APIRouter()


def repository(request: Request) -> ModelRepository:
    return request.app.state.repository


@router.post("/v2/repository/index", openapi_extra=body_schema(IndexBody), responses=error_responses(401, *BODY_ERRORS))
async def index(request: Request):
    """Every model name with the bundle (content hash: `version`) it serves, older bundles robots still use, and
    the bundle directories under --bundle-dir that are not loaded (Triton's index: a JSON array)."""
    authorize(request)
    body = await json_body(request, IndexBody, required=False)
    return JSONResponse(repository(request).index(body.ready))


@router.post(
    "/v2/repository/models/{name}/load", openapi_extra=LOAD_BODY,
    responses=error_responses(401, 404, 409, 500, *BODY_ERRORS),
)  # fmt: skip
async def load(name: str, request: Request):
    """Load (or replace) the bundle a model name serves, checked in full first: JSON {"parameters": {"path"}} (a
    directory under --bundle-dir; default: the name), or the bundle's files as a tar body."""
    authorize(request)
    if request.headers.get("content-type", "").split(";")[0].strip() in TAR_TYPES:
        data = await read_body(request, settings(request).max_body_bytes, settings(request).body_timeout_s)
        return await in_thread(repository(request).load_tar, name, data)
    body = await json_body(request, LoadBody, required=False)
    return await in_thread(repository(request).load_dir, name, body.parameters.path)


@router.post(
    "/v2/repository/models/{name}/unload", openapi_extra=body_schema(UnloadBody),
    responses=error_responses(401, 404, 409, *BODY_ERRORS),
)  # fmt: skip
async def unload(name: str, request: Request):
    """Stop serving a model name: refused (409 model_in_use) while robots are bound to it, unless
    {"parameters": {"force": true}}, which stops them (they hold) first."""
    authorize(request)
    body = await json_body(request, UnloadBody, required=False)
    return await in_thread(repository(request).unload, name, body.parameters.force)
