"""The policy server's HTTP side: the FastAPI app, assembled from the routers of server/routes/ (one per resource),
which only translate HTTP to the use cases of server/service.py (register, adapt, rollback, stop, resume, delete),
and the errors back to JSON {error, detail}; Zenoh serves the actions (server/zenoh_io.py, docs/protocol.md).

One process. The Zenoh session is opened in the app's lifespan. Adaptation runs in a worker process, never on the
event loop and never on the act path; its result is checked (finite weights, losses and actions) and only then
installed for the robot atomically with a new version number; a rejected, refused or failed adaptation leaves the
previous policy serving. Every request body is read by one size- and time-limited reader, parsed with bounds and
validated against the schema the OpenAPI document shows.
"""

from __future__ import annotations

import gc
import json
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import zenoh
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from dmil_deploy.protocol import zenoh_config
from server.adaptation import AdaptationPool
from server.bodies import (
    AdaptBody,
    BodyDeadline,
    DrainUnreadBody,
    IndexBody,
    LoadBody,
    RecordBody,
    RegisterBody,
    RollbackBody,
    UnloadBody,
)
from server.metrics import Metrics
from server.recorder import Recorder
from server.registry import Registry
from server.repository import ModelRepository, clean_store, restore_models
from server.routes import ROUTERS
from server.routes.errors import add_error_handlers
from server.service import RobotService, serve_restored
from server.settings import ServerSettings, random_server_id
from server.zenoh_io import ZenohServer

__all__ = ["ServerSettings", "create_app", "random_server_id"]

log = logging.getLogger("dmil.server")


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """The registry restored, the Zenoh session open and the adaptation workers started for the app's life."""
    settings: ServerSettings = app.state.settings
    registry = Registry(settings.bundles, settings.state_dir, settings.keep_versions, settings.backend)
    for warning in [*restore_models(registry, settings.bundles), *registry.restore()]:
        log.warning(warning)
    clean_store(registry, settings.bundles)
    cfg = zenoh_config(settings.zenoh_mode, settings.zenoh_listen, settings.zenoh_connect, settings.zenoh_config_file)
    routed = json.loads(cfg.get_json("mode")) == "client"  # read before open, which takes the config
    session = zenoh.open(cfg)
    metrics = app.state.metrics
    recorder = Recorder(settings.record, metrics)
    zs = ZenohServer(
        session, registry, metrics, settings.server_id, settings.reads, routed, settings.rate_limit, recorder
    )
    serve_restored(registry, zs)
    pool = AdaptationPool(settings.adapt_workers, settings.adapt_threads)
    app.state.registry, app.state.zenoh, app.state.adaptations, app.state.recorder = registry, zs, pool, recorder
    app.state.service = RobotService(registry, zs, pool, metrics, settings.backend)
    app.state.repository = ModelRepository(
        registry, app.state.service.apply_stopped, settings.bundle_dir, settings.bundles, settings.rate_limit,
        settings.max_body_bytes,
    )  # fmt: skip
    # What start-up made (torch, the bundles, the policies) lives as long as the server: frozen, a garbage
    # collection never walks it again, so one that a thread triggers (the recorder's, say) takes well under a
    # millisecond of the interpreter lock instead of tens, which every act reply would wait out
    gc.freeze()
    failed = sum(r.failure is not None for r in registry.robots.values())
    log.info(
        "serving models %s, %d robots restored (%d set aside as failed), server id %s",
        sorted(registry.models),
        len(registry.robots) - failed,
        failed,
        settings.server_id,
    )
    try:
        yield
    finally:
        zs.close()
        session.close()
        recorder.close()  # after the last act: the open episodes are finished
        app.state.adaptations.close()


def openapi_document(app: FastAPI) -> dict[str, Any]:
    """FastAPI's document, with the schemas of the bodies that the routes read themselves (size- and time-limited)."""
    if app.openapi_schema is None:
        doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        for model in (AdaptBody, RegisterBody, RollbackBody, LoadBody, UnloadBody, IndexBody, RecordBody):
            schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
            schemas.update(schema.pop("$defs", {}))
            schemas[model.__name__] = schema
        app.openapi_schema = doc
    return app.openapi_schema


def create_app(settings: ServerSettings) -> FastAPI:
    app = FastAPI(
        title="dmil-server",
        version="1",
        lifespan=lifespan,
        description="Few-shot adaptation (POST /adapt) of DMIL hierarchies; actions over Zenoh "
        "(dmil/@v1/robots/<id>/act). See docs/protocol.md.",
    )
    app.state.settings, app.state.metrics = settings, Metrics()
    app.openapi = lambda: openapi_document(app)  # type: ignore[method-assign]
    # inside DrainUnreadBody (added later, so outermost), which must drain past the deadline the app was refused at
    app.add_middleware(BodyDeadline, max_s=settings.body_deadline_s)
    # an early answer (413 on a declared length, 401 to an upload) reaches a client that is still sending its body
    app.add_middleware(DrainUnreadBody, max_bytes=2 * settings.max_body_bytes, max_s=settings.body_timeout_s)
    add_error_handlers(app)
    for router in ROUTERS:
        app.include_router(router)
    return app
