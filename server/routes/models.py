"""The models (bundles) this server serves."""

from __future__ import annotations

from fastapi import APIRouter, Request

from server.bodies import error_responses
from server.routes.request import registry
from server.spec import model_metadata

router = APIRouter()


@router.get("/v2/models")
async def models(request: Request):
    return {"models": [model_metadata(b) for b in registry(request).models.values()]}


@router.get("/v2/models/{name}", responses=error_responses(404, 422))
async def model(name: str, request: Request):
    return model_metadata(registry(request).models[registry(request).model(name)])
