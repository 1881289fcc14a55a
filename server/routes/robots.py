"""The robots: list, register, delete, roll back, stop, resume, and each one's spec."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from server.bodies import BODY_ERRORS, RegisterBody, RollbackBody, body_schema, error_responses
from server.routes.request import authorize, json_body, registry, service
from server.spec import robot_spec

# what the OpenAPI document declares besides success (each with the {error, detail} body)
ROBOT_ERRORS = error_responses(404, 422)  # an unknown robot, or an id that is none
CHANGE_ERRORS = error_responses(401, 404, 409, 422)  # a change to a registered robot (409: adapting, set aside)
REGISTERED = {201: {"description": "registered (200: it already was)"}}

router = APIRouter()


@router.get("/robots")
async def robots(request: Request):
    return {"robots": [r.describe() for r in list(registry(request).robots.values())]}


@router.get("/robots/{robot_id}", responses=ROBOT_ERRORS)
async def get_robot(robot_id: str, request: Request):
    return registry(request).robot(robot_id).describe()


@router.put(
    "/robots/{robot_id}", openapi_extra=body_schema(RegisterBody),
    responses=REGISTERED | error_responses(401, 404, 409, 503, *BODY_ERRORS),
)  # fmt: skip
async def put_robot(robot_id: str, request: Request):
    authorize(request)
    body = await json_body(request, RegisterBody, required=False)
    if body.rebind and robot_id in registry(request).robots:
        robot, created = await service(request).rebind(robot_id, body.model), False
    else:
        robot, created = await service(request).register(robot_id, body.model)
    # the reply key is given only here and by /adapt, to the authenticated caller: never by a GET or over Zenoh
    return JSONResponse({**robot.describe(), "reply_key": robot.reply_key}, status_code=201 if created else 200)


@router.delete("/robots/{robot_id}", responses=CHANGE_ERRORS)
async def delete_robot(robot_id: str, request: Request):
    authorize(request)
    await service(request).delete(robot_id)
    return {"deleted": robot_id}


@router.post(
    "/robots/{robot_id}/rollback", openapi_extra=body_schema(RollbackBody),
    responses=error_responses(401, 404, 409, *BODY_ERRORS),
)  # fmt: skip
async def rollback(robot_id: str, request: Request):
    authorize(request)
    body = await json_body(request, RollbackBody)
    return (await service(request).rollback(robot_id, body.version)).describe()


async def set_stopped(robot_id: str, request: Request, stopped: bool) -> dict[str, Any]:
    authorize(request)
    return (await service(request).set_stopped(robot_id, stopped)).describe()


@router.post("/robots/{robot_id}/stop", responses=CHANGE_ERRORS)
async def stop(robot_id: str, request: Request):
    """The robot gets its hold action (with "stopped": true) until resumed."""
    return await set_stopped(robot_id, request, True)


@router.post("/robots/{robot_id}/resume", responses=CHANGE_ERRORS)
async def resume(robot_id: str, request: Request):
    return await set_stopped(robot_id, request, False)


@router.get("/robots/{robot_id}/spec", responses=error_responses(404, 409, 422))
async def get_spec(robot_id: str, request: Request):
    return robot_spec(registry(request), registry(request).serving(robot_id))
