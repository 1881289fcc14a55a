"""Whether the server is up and ready, and its Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, PlainTextResponse, Response

router = APIRouter()


@router.get("/v2/health/live")
async def live():
    return {"live": True}


@router.get("/v2/health/ready", responses={503: {"description": 'not ready yet: {"ready": false}'}})
async def ready(request: Request):
    ok = bool(getattr(request.app.state, "registry", None) and request.app.state.registry.models)
    return JSONResponse({"ready": ok}, status_code=200 if ok else 503)


@router.get("/metrics", response_class=PlainTextResponse)
async def prometheus(request: Request):
    body, content_type = request.app.state.metrics.render(request.headers.get("accept"))
    return Response(body, headers={"Content-Type": content_type})
