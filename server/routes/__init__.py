"""The HTTP routes, one APIRouter per resource: health (liveness, readiness, metrics), models, repository (load,
unload, index), page (the operator page and its live feed), robots, recordings (the flight recorder's episodes),
adapt. Each only translates HTTP to the use cases of server/service.py; request.py holds what they share (the app's
state, authorization, the JSON body), errors.py the {error, detail} answers. server/app.py assembles them."""

from __future__ import annotations

from fastapi import APIRouter

from server.routes import adapt, health, models, page, recordings, repository, robots

ROUTERS: tuple[APIRouter, ...] = (
    health.router, models.router, repository.router, page.router, robots.router, recordings.router, adapt.router,
)  # fmt: skip
