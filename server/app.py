"""The policy server: FastAPI for registration and adaptation, Zenoh for actions (docs/protocol.md).

One process. The Zenoh session is opened in the app's lifespan. Adaptation runs in a worker thread, never on
the event loop and never on the act path; its result is installed for the robot atomically with a new version
number, and a rejected or failed adaptation leaves the previous policy serving.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, PlainTextResponse

from dmil_deploy.bundle import Bundle
from dmil_deploy.runtime import AdaptSettings, InputError, adapt, validate_demos

from .metrics import Metrics
from .models import Registry, Robot, ServerError
from .uploads import demos_from_hdf5, demos_from_json, demos_from_npz, parse_settings
from .zenoh_io import ZenohServer, robot_spec, zenoh_config

log = logging.getLogger("dmil.server")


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
    server_id: str = field(default_factory=lambda: uuid.uuid4().hex[:12])
    adapt_workers: int = 1


def error_response(status: int, code: str, detail: str) -> JSONResponse:
    return JSONResponse({"error": code, "detail": detail}, status_code=status)


def create_app(settings: ServerSettings) -> FastAPI:
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        registry = Registry(settings.bundles, settings.state_dir, settings.keep_versions)
        for warning in registry.restore():
            log.warning(warning)
        session = zenoh.open(
            zenoh_config(settings.zenoh_mode, settings.zenoh_listen, settings.zenoh_connect, settings.zenoh_config_file)
        )
        zs = ZenohServer(session, registry, metrics, settings.server_id)
        for robot in registry.robots.values():
            zs.serve(robot)
        app.state.registry, app.state.zenoh = registry, zs
        app.state.executor = ThreadPoolExecutor(settings.adapt_workers, thread_name_prefix="adapt")
        log.info(
            "serving models %s, %d robots restored, server id %s",
            sorted(settings.bundles),
            len(registry.robots),
            settings.server_id,
        )
        try:
            yield
        finally:
            zs.close()
            session.close()
            app.state.executor.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(
        title="dmil-server",
        version="1",
        lifespan=lifespan,
        description="Few-shot adaptation (POST /adapt) of DMIL hierarchies; actions over Zenoh "
        "(dmil/@v1/robots/<id>/act). See docs/protocol.md.",
    )

    @app.exception_handler(ServerError)
    async def on_server_error(request: Request, err: ServerError):
        metrics.error(err.code)
        return error_response(err.status, err.code, err.detail)

    def authorize(request: Request) -> None:
        if settings.token is None:
            return
        header = request.headers.get("authorization", "")
        if not header.startswith("Bearer "):
            raise ServerError(401, "unauthorized", "this call changes state: send 'Authorization: Bearer <token>'")
        if not hmac.compare_digest(header[7:].encode(), settings.token.encode()):
            raise ServerError(401, "unauthorized", "wrong bearer token")

    def registry(request: Request) -> Registry:
        return request.app.state.registry

    # ------------------------------------------------------------------------------------------ health, models
    @app.get("/v2/health/live")
    async def live():
        return {"live": True}

    @app.get("/v2/health/ready")
    async def ready(request: Request):
        ok = bool(getattr(request.app.state, "registry", None) and request.app.state.registry.models)
        return JSONResponse({"ready": ok}, status_code=200 if ok else 503)

    @app.get("/v2/models")
    async def models(request: Request):
        return {"models": [model_metadata(b) for b in registry(request).models.values()]}

    @app.get("/v2/models/{name}")
    async def model(name: str, request: Request):
        return model_metadata(registry(request).models[registry(request).model(name)])

    @app.get("/metrics", response_class=PlainTextResponse)
    async def prometheus():
        return PlainTextResponse(metrics.render(), media_type="text/plain; version=0.0.4")

    # ------------------------------------------------------------------------------------------ robots
    @app.get("/robots")
    async def robots(request: Request):
        return {"robots": [r.describe() for r in registry(request).robots.values()]}

    @app.get("/robots/{robot_id}")
    async def get_robot(robot_id: str, request: Request):
        return registry(request).robot(robot_id).describe()

    @app.put("/robots/{robot_id}")
    async def put_robot(robot_id: str, request: Request):
        authorize(request)
        body = await read_json(request, settings.max_body_bytes, required=False)
        robot, created = registry(request).register(robot_id, body.get("model"))
        request.app.state.zenoh.serve(robot)
        return JSONResponse(robot.describe(), status_code=201 if created else 200)

    @app.delete("/robots/{robot_id}")
    async def delete_robot(robot_id: str, request: Request):
        authorize(request)
        robot = registry(request).robot(robot_id)
        if robot.adapting:
            raise ServerError(409, "adapting", f"robot {robot_id!r} is adapting; try again when it is done")
        request.app.state.zenoh.unserve(robot_id)
        registry(request).delete(robot)
        return {"deleted": robot_id}

    @app.post("/robots/{robot_id}/rollback")
    async def rollback(robot_id: str, request: Request):
        authorize(request)
        body = await read_json(request, settings.max_body_bytes)
        if not isinstance(body.get("version"), int):
            raise ServerError(422, "bad_request", 'send {"version": <int>} (0 = the base hierarchy)')
        robot = registry(request).robot(robot_id)
        await asyncio.get_running_loop().run_in_executor(None, registry(request).rollback, robot, body["version"])
        return robot.describe()

    def set_stopped(robot_id: str, request: Request, stopped: bool) -> dict[str, Any]:
        authorize(request)
        robot = registry(request).robot(robot_id)
        registry(request).set_stopped(robot, stopped)
        return robot.describe()

    @app.post("/robots/{robot_id}/stop")
    async def stop(robot_id: str, request: Request):
        """The robot gets its hold action (with "stopped": true) until resumed."""
        return set_stopped(robot_id, request, True)

    @app.post("/robots/{robot_id}/resume")
    async def resume(robot_id: str, request: Request):
        return set_stopped(robot_id, request, False)

    @app.get("/robots/{robot_id}/spec")
    async def get_spec(robot_id: str, request: Request):
        return robot_spec(registry(request), registry(request).robot(robot_id))

    # ------------------------------------------------------------------------------------------ adaptation
    @app.post("/adapt")
    async def post_adapt(request: Request):
        authorize(request)
        reg = registry(request)
        robot_id, model_name, demos, raw_settings = await parse_adapt_request(request, reg, settings.max_body_bytes)
        existing = reg.robots.get(robot_id)
        name = existing.model if existing is not None and model_name is None else reg.model(model_name)
        if existing is not None and existing.model != name:
            raise ServerError(
                409, "bound_to_other_model", f"robot {robot_id!r} is bound to model {existing.model!r}, not {name!r}"
            )
        bundle = reg.models[name]
        try:
            validate_demos(bundle, demos, clip_actions=False)  # cheap, before registering anything
        except InputError as err:
            raise ServerError(422, err.code, err.detail) from err
        opts = AdaptSettings(**parse_settings(raw_settings))
        robot, _ = reg.register(robot_id, name)
        request.app.state.zenoh.serve(robot)
        claim(robot)
        start = time.perf_counter()
        try:
            loop = asyncio.get_running_loop()
            policy = await loop.run_in_executor(request.app.state.executor, adapt, bundle, demos, opts)
            report = policy.report.to_dict()
            version = await loop.run_in_executor(request.app.state.executor, reg.install, robot, policy, report)
        except InputError as err:
            metrics.adaptation("rejected")
            raise ServerError(422, err.code, err.detail) from err
        except Exception:
            metrics.adaptation("failed")
            log.exception("adaptation of robot %s failed; the previous policy keeps serving", robot_id)
            raise ServerError(
                500, "adaptation_failed", "adaptation failed; the previous policy keeps serving"
            ) from None
        finally:
            robot.adapting = False
        metrics.adaptation("ok", time.perf_counter() - start)
        return {"robot_id": robot_id, "model": name, "version": version, "report": report}

    return app


def claim(robot: Robot) -> None:
    with robot.lock:
        if robot.adapting:
            raise ServerError(409, "adapting", f"robot {robot.robot_id!r} is already adapting; one at a time")
        robot.adapting = True


DRAIN_LIMIT = 256 * 1024 * 1024  # an oversized body is read and dropped up to this, so the client sees the 413


async def too_large(request: Request, limit: int, declared: str | None) -> ServerError:
    drained = 0
    async for chunk in request.stream():
        drained += len(chunk)
        if drained > DRAIN_LIMIT:
            break
    size = f"{declared} bytes" if declared else "the request body"
    return ServerError(413, "too_large", f"{size} exceeds the limit of {limit} bytes (--max-body-mb)")


async def read_body(request: Request, limit: int) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise await too_large(request, limit, declared)
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise await too_large(request, limit, declared)
        chunks.append(chunk)
    body = b"".join(chunks)
    if declared is not None and declared.isdigit() and len(body) != int(declared):
        raise ServerError(400, "truncated", f"body has {len(body)} of the {declared} bytes declared")
    return body


async def read_json(request: Request, limit: int, required: bool = True) -> dict[str, Any]:
    body = await read_body(request, limit)
    if not body and not required:
        return {}
    ctype = request.headers.get("content-type", "")
    if not ctype.startswith("application/json"):
        raise ServerError(415, "unsupported_media_type", f"send application/json, not {ctype or 'nothing'!r}")
    try:
        data = json.loads(body)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ServerError(422, "bad_json", f"the body is not valid JSON ({err})") from err
    if not isinstance(data, dict):
        raise ServerError(422, "bad_json", "the body must be a JSON object")
    return data


async def parse_adapt_request(request: Request, reg: Registry, limit: int):
    """(robot_id, model or None, demos, settings) from a JSON body or a multipart upload."""
    ctype = request.headers.get("content-type", "")
    if ctype.startswith("application/json"):
        body = await read_json(request, limit)
        robot_id = body.get("robot_id")
        if not isinstance(robot_id, str):
            raise ServerError(422, "bad_request", "'robot_id' (a string) is required")
        if "demonstrations" not in body:
            raise ServerError(422, "empty", "'demonstrations' is required (a list of {observations, actions})")
        return robot_id, body.get("model"), demos_from_json(body["demonstrations"]), body.get("settings")
    if ctype.startswith("multipart/form-data"):
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            raise await too_large(request, limit, declared)
        try:
            form = await request.form(max_part_size=limit)
        except Exception as err:
            raise ServerError(422, "bad_multipart", f"the multipart body cannot be parsed ({err})") from err
        robot_id, upload = form.get("robot_id"), form.get("file")
        if not isinstance(robot_id, str):
            raise ServerError(422, "bad_request", "form field 'robot_id' is required")
        if upload is None or isinstance(upload, str):
            raise ServerError(422, "empty", "form field 'file' (an .npz or .hdf5 upload) is required")
        data = await upload.read()
        model = form.get("model") if isinstance(form.get("model"), str) else None
        filename = (upload.filename or "").lower()
        if filename.endswith((".hdf5", ".h5")):
            existing = reg.robots.get(robot_id)
            name = existing.model if existing is not None and model is None else reg.model(model)
            demos = demos_from_hdf5(data, reg.models[name].spec["obs_keys"])
        elif filename.endswith(".npz"):
            demos = demos_from_npz(data)
        else:
            raise ServerError(415, "unsupported_media_type", f"upload an .npz or .hdf5 file, not {filename!r}")
        return robot_id, model, demos, form.get("settings")
    raise ServerError(
        415,
        "unsupported_media_type",
        f"POST /adapt takes application/json or multipart/form-data, not {ctype or 'nothing'!r}",
    )


def model_metadata(bundle: Bundle) -> dict[str, Any]:
    spec = bundle.spec
    return {
        "name": spec["name"],
        "versions": ["1"],
        "platform": "dmil-hierarchy",
        "inputs": [{"name": "observation", "datatype": "FP32", "shape": [-1, spec["obs_dim"]]}],
        "outputs": [
            {"name": "action", "datatype": "FP32", "shape": [-1, spec["act_dim"]]},
            {"name": "skill", "datatype": "INT64", "shape": [-1]},
            {"name": "skill_probs", "datatype": "FP32", "shape": [-1, spec["num_skills"]]},
        ],
        "parameters": {
            k: spec[k]
            for k in (
                "embodiment",
                "control_rate_hz",
                "num_skills",
                "obs_keys",
                "channels",
                "hold_action",
                "act_bounds",
                "adaptation",
            )
        },
    }
