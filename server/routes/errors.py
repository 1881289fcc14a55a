"""Every error as JSON {error, detail} (docs/protocol.md lists the codes), each counted in the metrics by code."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from server.errors import ServerError

log = logging.getLogger("dmil.server")

HTTP_CODES = {404: "not_found", 405: "method_not_allowed"}


def error_response(status: int, code: str, detail: str) -> JSONResponse:
    return JSONResponse({"error": code, "detail": detail}, status_code=status)


async def on_server_error(request: Request, err: ServerError) -> JSONResponse:
    request.app.state.metrics.error(err.code)
    return error_response(err.status, err.code, err.detail)


async def on_http_error(request: Request, err: StarletteHTTPException) -> JSONResponse:
    code = HTTP_CODES.get(err.status_code, f"http_{err.status_code}")
    request.app.state.metrics.error(code)
    detail = f"{request.method} {request.url.path}: {err.detail}"
    return JSONResponse({"error": code, "detail": detail}, status_code=err.status_code, headers=err.headers)


async def on_validation_error(request: Request, err: RequestValidationError) -> JSONResponse:
    request.app.state.metrics.error("bad_request")
    first = err.errors()[0] if err.errors() else {"loc": (), "msg": "invalid request"}
    return error_response(422, "bad_request", f"{'.'.join(map(str, first['loc']))}: {first['msg']}")


async def on_unexpected(request: Request, err: Exception) -> JSONResponse:
    request.app.state.metrics.error("internal")
    log.exception("unexpected error in %s %s", request.method, request.url.path)
    return error_response(500, "internal", f"unexpected server error ({type(err).__name__}); it is logged")


def add_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ServerError, on_server_error)
    app.add_exception_handler(StarletteHTTPException, on_http_error)
    app.add_exception_handler(RequestValidationError, on_validation_error)
    app.add_exception_handler(Exception, on_unexpected)
