"""The policy server's HTTP side: FastAPI routes that only translate HTTP to the use cases of server/service.py
(register, adapt, rollback, stop, resume, delete), and the errors back to JSON {error, detail}; Zenoh serves the
actions (server/zenoh_io.py, docs/protocol.md).

One process. The Zenoh session is opened in the app's lifespan. Adaptation runs in a worker process, never on the
event loop and never on the act path; its result is checked (finite weights, losses and actions) and only then
installed for the robot atomically with a new version number; a rejected, refused or failed adaptation leaves the
previous policy serving. Every request body is read by one size- and time-limited reader, parsed with bounds and
validated against the schema the OpenAPI document shows.
"""

from __future__ import annotations

import hmac
import json
import logging
import uuid
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from dmil_deploy.deploy.bundle import Bundle
from dmil_deploy.protocol import zenoh_config
from server.adaptation import AdaptationPool
from server.bodies import (
    ADAPT_MULTIPART_SCHEMA,
    BODY_ERRORS,
    AdaptBody,
    DrainUnreadBody,
    RegisterBody,
    RollbackBody,
    body_schema,
    error_responses,
    parse_object,
    read_body,
    validated,
)
from server.errors import ServerError
from server.metrics import Metrics
from server.page import add_operator_page
from server.rate_limit import RateLimit
from server.registry import Registry
from server.service import RobotService, serve_restored
from server.spec import model_metadata, robot_spec
from server.uploads import parse_adapt_request
from server.zenoh_io import ZenohServer

log = logging.getLogger("dmil.server")


def random_server_id() -> str:
    """A server's id on the Zenoh network when it is given none."""
    return uuid.uuid4().hex[:12]


@dataclass
class ServerSettings:
    bundles: dict[str, Bundle]
    state_dir: Path
    token: str | None  # None: insecure (explicitly asked for)
    zenoh_mode: str = "peer"
    zenoh_listen: list[str] = field(default_factory=list)
    zenoh_connect: list[str] = field(default_factory=list)
    zenoh_config_file: str | None = None
    keep_versions: int = 5
    max_body_bytes: int = 64 * 1024 * 1024
    body_timeout_s: float = 10.0  # the longest wait for the next chunk of a request body
    server_id: str = field(default_factory=random_server_id)
    adapt_workers: int = 1
    adapt_threads: int = 1  # torch threads of each adaptation worker
    backend: str = "numpy"  # how policies compute actions: one of BACKENDS (the same after a restart), or auto
    reads: str = "open"  # who may query act / spec: anyone ("open") or only clients holding the reply key ("robots")
    rate_limit: RateLimit | None = None  # --max-action-delta: None serves the actions as the policies compute them


HTTP_CODES = {404: "not_found", 405: "method_not_allowed"}
# what the OpenAPI document declares besides success (each with the {error, detail} body)
ROBOT_ERRORS = error_responses(404, 422)  # an unknown robot, or an id that is none
CHANGE_ERRORS = error_responses(401, 404, 409, 422)  # a change to a registered robot (409: adapting, set aside)
REGISTERED = {201: {"description": "registered (200: it already was)"}}


def error_response(status: int, code: str, detail: str) -> JSONResponse:
    return JSONResponse({"error": code, "detail": detail}, status_code=status)


def create_app(settings: ServerSettings) -> FastAPI:
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        registry = Registry(settings.bundles, settings.state_dir, settings.keep_versions, settings.backend)
        for warning in registry.restore():
            log.warning(warning)
        cfg = zenoh_config(
            settings.zenoh_mode, settings.zenoh_listen, settings.zenoh_connect, settings.zenoh_config_file
        )
        routed = json.loads(cfg.get_json("mode")) == "client"  # read before open, which takes the config
        session = zenoh.open(cfg)
        zs = ZenohServer(session, registry, metrics, settings.server_id, settings.reads, routed, settings.rate_limit)
        serve_restored(registry, zs)
        pool = AdaptationPool(settings.adapt_workers, settings.adapt_threads)
        app.state.registry, app.state.zenoh, app.state.adaptations = registry, zs, pool
        app.state.service = RobotService(registry, zs, pool, metrics, settings.backend)
        failed = sum(r.failure is not None for r in registry.robots.values())
        log.info(
            "serving models %s, %d robots restored (%d set aside as failed), server id %s",
            sorted(settings.bundles),
            len(registry.robots) - failed,
            failed,
            settings.server_id,
        )
        try:
            yield
        finally:
            zs.close()
            session.close()
            app.state.adaptations.close()

    app = FastAPI(
        title="dmil-server",
        version="1",
        lifespan=lifespan,
        description="Few-shot adaptation (POST /adapt) of DMIL hierarchies; actions over Zenoh "
        "(dmil/@v1/robots/<id>/act). See docs/protocol.md.",
    )

    def openapi() -> dict:
        if app.openapi_schema is None:
            doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            schemas = doc.setdefault("components", {}).setdefault("schemas", {})
            for model in (AdaptBody, RegisterBody, RollbackBody):
                schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
                schemas.update(schema.pop("$defs", {}))
                schemas[model.__name__] = schema
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi
    # an early answer (413 on a declared length, 401 to an upload) reaches a client that is still sending its body
    app.add_middleware(DrainUnreadBody, max_bytes=2 * settings.max_body_bytes, max_s=settings.body_timeout_s)

    # ------------------------------------------------------------------------------------------ errors
    @app.exception_handler(ServerError)
    async def on_server_error(request: Request, err: ServerError):
        metrics.error(err.code)
        return error_response(err.status, err.code, err.detail)

    @app.exception_handler(StarletteHTTPException)
    async def on_http_error(request: Request, err: StarletteHTTPException):
        code = HTTP_CODES.get(err.status_code, f"http_{err.status_code}")
        metrics.error(code)
        detail = f"{request.method} {request.url.path}: {err.detail}"
        return JSONResponse({"error": code, "detail": detail}, status_code=err.status_code, headers=err.headers)

    @app.exception_handler(RequestValidationError)
    async def on_validation_error(request: Request, err: RequestValidationError):
        metrics.error("bad_request")
        first = err.errors()[0] if err.errors() else {"loc": (), "msg": "invalid request"}
        return error_response(422, "bad_request", f"{'.'.join(map(str, first['loc']))}: {first['msg']}")

    @app.exception_handler(Exception)
    async def on_unexpected(request: Request, err: Exception):
        metrics.error("internal")
        log.exception("unexpected error in %s %s", request.method, request.url.path)
        return error_response(500, "internal", f"unexpected server error ({type(err).__name__}); it is logged")

    def authorize(request: Request, why: str = "this call changes state") -> None:
        if settings.token is None:
            return
        header = request.headers.get("authorization", "")
        if not header.startswith("Bearer "):
            raise ServerError(401, "unauthorized", f"{why}: send 'Authorization: Bearer <token>'")
        if not hmac.compare_digest(header[7:].encode(), settings.token.encode()):
            raise ServerError(401, "unauthorized", "wrong bearer token")

    def authorize_read(request: Request) -> None:
        """--reads robots protects what the robots do: the operator page's live feed needs the token too."""
        if settings.reads == "robots":
            authorize(request, "this server's reads are protected (--reads robots)")

    def registry(request: Request) -> Registry:
        return request.app.state.registry

    def service(request: Request) -> RobotService:
        return request.app.state.service

    async def json_body(request: Request, schema: type, required: bool = True):
        body = await read_body(request, settings.max_body_bytes, settings.body_timeout_s)
        if not body and not required:
            return schema()
        ctype = request.headers.get("content-type", "")
        if not ctype.startswith("application/json"):
            raise ServerError(415, "unsupported_media_type", f"send application/json, not {ctype or 'nothing'!r}")
        return validated(schema, parse_object(body))

    # ------------------------------------------------------------------------------------------ health, models
    @app.get("/v2/health/live")
    async def live():
        return {"live": True}

    @app.get("/v2/health/ready", responses={503: {"description": 'not ready yet: {"ready": false}'}})
    async def ready(request: Request):
        ok = bool(getattr(request.app.state, "registry", None) and request.app.state.registry.models)
        return JSONResponse({"ready": ok}, status_code=200 if ok else 503)

    @app.get("/v2/models")
    async def models(request: Request):
        return {"models": [model_metadata(b) for b in registry(request).models.values()]}

    @app.get("/v2/models/{name}", responses=error_responses(404, 422))
    async def model(name: str, request: Request):
        return model_metadata(registry(request).models[registry(request).model(name)])

    @app.get("/metrics", response_class=PlainTextResponse)
    async def prometheus(request: Request):
        body, content_type = metrics.render(request.headers.get("accept"))
        return Response(body, headers={"Content-Type": content_type})

    # ------------------------------------------------------------------------------------------ operator page
    shown = {"server_id": settings.server_id, "reads": settings.reads, "token_required": settings.token is not None}
    add_operator_page(app, shown, authorize_read)  # GET /, /ui/app.js, /ui/style.css, GET /ui/live (server/page.py)

    # ------------------------------------------------------------------------------------------ robots
    @app.get("/robots")
    async def robots(request: Request):
        return {"robots": [r.describe() for r in list(registry(request).robots.values())]}

    @app.get("/robots/{robot_id}", responses=ROBOT_ERRORS)
    async def get_robot(robot_id: str, request: Request):
        return registry(request).robot(robot_id).describe()

    @app.put(
        "/robots/{robot_id}", openapi_extra=body_schema(RegisterBody),
        responses=REGISTERED | error_responses(401, 404, 409, 503, *BODY_ERRORS),
    )  # fmt: skip
    async def put_robot(robot_id: str, request: Request):
        authorize(request)
        body = await json_body(request, RegisterBody, required=False)
        robot, created = await service(request).register(robot_id, body.model)
        # the reply key is given only here and by /adapt, to the authenticated caller: never by a GET or over Zenoh
        return JSONResponse({**robot.describe(), "reply_key": robot.reply_key}, status_code=201 if created else 200)

    @app.delete("/robots/{robot_id}", responses=CHANGE_ERRORS)
    async def delete_robot(robot_id: str, request: Request):
        authorize(request)
        await service(request).delete(robot_id)
        return {"deleted": robot_id}

    @app.post(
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

    @app.post("/robots/{robot_id}/stop", responses=CHANGE_ERRORS)
    async def stop(robot_id: str, request: Request):
        """The robot gets its hold action (with "stopped": true) until resumed."""
        return await set_stopped(robot_id, request, True)

    @app.post("/robots/{robot_id}/resume", responses=CHANGE_ERRORS)
    async def resume(robot_id: str, request: Request):
        return await set_stopped(robot_id, request, False)

    @app.get("/robots/{robot_id}/spec", responses=error_responses(404, 409, 422))
    async def get_spec(robot_id: str, request: Request):
        return robot_spec(registry(request), registry(request).serving(robot_id))

    # ------------------------------------------------------------------------------------------ adaptation
    @app.post(
        "/adapt", openapi_extra=body_schema(AdaptBody, ADAPT_MULTIPART_SCHEMA),
        responses=error_responses(401, 404, 409, 500, 503, *BODY_ERRORS),
    )  # fmt: skip
    async def post_adapt(request: Request):
        authorize(request)
        robot_id, model_name, demos, opts = await parse_adapt_request(
            request, registry(request), settings.max_body_bytes, settings.body_timeout_s
        )
        return await service(request).adapt(robot_id, model_name, demos, opts)

    return app
