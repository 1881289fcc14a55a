"""The operator page (docs/status-page.md): `GET /` and its script and style sheet under `/ui/` (package files in
server/ui/, no build step, nothing fetched from anywhere else), and its live feed `GET /ui/live`, which the page
polls with fetch(). The page's files carry no data and are served to anyone; the robots' data comes from the feed
only, under the server's read rule (`--reads robots`: the bearer token). Every change the page makes is a call of
the existing API (stop, resume, rollback, delete, POST /adapt) with the operator's token; this module adds none."""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from importlib.resources import files
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from server.bodies import error_responses
from server.recorder import Recorder
from server.registry import Registry
from server.routes.request import authorize_read, settings

# No inline or remote script or style: everything the page runs and wears comes from this server, as files.
CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
    "object-src 'none'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
PAGE_HEADERS = {
    "Content-Security-Policy": CSP,
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}
EPISODES_SHOWN = 5  # a robot's newest recorded episodes on its card (GET /robots/{id}/episodes lists them all)
FEED_HEADERS = {"X-Content-Type-Options": "nosniff", "Cache-Control": "no-store"}
ASSETS = {  # route -> (file in server/ui/, content type)
    "/": ("index.html", "text/html; charset=utf-8"),
    "/ui/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/ui/style.css": ("style.css", "text/css; charset=utf-8"),
}


def live_view(registry: Registry, server: dict[str, Any], recorder: Recorder) -> dict[str, Any]:
    """Every robot as `GET /robots/{id}` describes it, with its model's embodiment and skill count, its live
    figures (server/live.py) and its last recorded episodes, and what the page needs of the server."""
    robots = []
    for robot in sorted(list(registry.robots.values()), key=lambda r: r.robot_id):
        spec = robot.active.bundle.spec if robot.active is not None else {}
        episodes = recorder.store.listing(robot.robot_id)[-EPISODES_SHOWN:] if recorder.settings is not None else []
        robots.append({
            **robot.describe(), "embodiment": spec.get("embodiment"), "num_skills": spec.get("num_skills"),
            "live": robot.live.figures(), "recording": {**recorder.describe(robot), "episodes": episodes},
        })  # fmt: skip
    models = [{"name": n, "embodiment": b.spec.get("embodiment"), "num_skills": b.spec.get("num_skills"),
               "bundle": b.digest} for n, b in sorted(registry.models.items())]  # fmt: skip
    return {"server": {**server, "models": models, "now": time.time()}, "robots": robots}


def shown(request: Request) -> dict[str, Any]:
    """What the page shows of the server: its id, its read rule, whether a token is set."""
    given = settings(request)
    return {"server_id": given.server_id, "reads": given.reads, "token_required": given.token is not None}


def asset_route(body: bytes, ctype: str) -> Callable[[], Awaitable[Response]]:
    async def serve() -> Response:
        return Response(body, media_type=ctype, headers=PAGE_HEADERS)

    return serve


router = APIRouter()
for route, (name, ctype) in ASSETS.items():  # read once, at import
    content = files("server").joinpath("ui", name).read_bytes()
    router.add_api_route(route, asset_route(content, ctype), methods=["GET"], include_in_schema=False)


@router.get("/ui/live", responses=error_responses(401))
async def ui_live(request: Request):
    """The operator page's live feed: every robot (as GET /robots/{id}) with its act rate, compute-time
    percentiles, skill strip, drops and errors. With --reads robots it needs the bearer token."""
    authorize_read(request)
    state = request.app.state
    return JSONResponse(live_view(state.registry, shown(request), state.recorder), headers=FEED_HEADERS)
