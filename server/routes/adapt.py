"""POST /adapt: a robot's few-shot adaptation from uploaded or JSON demonstrations (server/uploads.py reads them)."""

from __future__ import annotations

from fastapi import APIRouter, Request

from server.bodies import ADAPT_MULTIPART_SCHEMA, BODY_ERRORS, AdaptBody, body_schema, error_responses
from server.routes.request import authorize, registry, service, settings
from server.uploads import parse_adapt_request

router = APIRouter()


@router.post(
    "/adapt", openapi_extra=body_schema(AdaptBody, ADAPT_MULTIPART_SCHEMA),
    responses=error_responses(401, 404, 409, 500, 503, *BODY_ERRORS),
)  # fmt: skip
async def post_adapt(request: Request):
    authorize(request)
    robot_id, model_name, demos, opts = await parse_adapt_request(
        request, registry(request), settings(request).max_body_bytes, settings(request).body_timeout_s
    )
    return await service(request).adapt(robot_id, model_name, demos, opts)
