"""The flight recorder's routes (server/recorder.py): turn a robot's recording on or off, list its episodes,
download one as its MCAP file or as a LeRobot dataset (a tar of the dataset directory). All need the bearer
token: a recording is what a robot saw and did."""

from __future__ import annotations

import io
import tarfile
import tempfile
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, Response

from dmil_deploy.data.recorded import read_episode
from dmil_deploy.data.recorded_lerobot import write_lerobot
from server.bodies import BODY_ERRORS, RecordBody, body_schema, error_responses
from server.errors import ServerError
from server.recorder import Recorder
from server.registry import check_robot_id
from server.routes.request import authorize, json_body, registry
from server.service import in_thread

FORMATS = ("mcap", "lerobot")
WHY = "recordings are what the robots saw and did"

router = APIRouter()


def recorder(request: Request) -> Recorder:
    return request.app.state.recorder


@router.post(
    "/robots/{robot_id}/record", openapi_extra=body_schema(RecordBody),
    responses=error_responses(401, 404, 409, *BODY_ERRORS),
)  # fmt: skip
async def record(robot_id: str, request: Request):
    """{"on": true}: record the robot's acts, an episode to a file (turning one on also arms a recorder that
    stopped on a full disk or its budget); {"on": false}: stop, closing its open episode."""
    authorize(request)
    body = await json_body(request, RecordBody)
    robot = registry(request).serving(robot_id)
    recorder(request).switch(robot, body.on)
    return {"robot_id": robot_id, **recorder(request).describe(robot)}


@router.get("/robots/{robot_id}/episodes", responses=error_responses(401, 404, 422))
async def episodes(robot_id: str, request: Request):
    """The robot's recorded episodes, oldest first, and whether it records now."""
    authorize(request, WHY)
    check_robot_id(robot_id)
    robot = registry(request).robots.get(robot_id)
    rec = recorder(request)
    listed = rec.store.listing(robot_id) if rec.settings is not None else []
    if robot is None and not listed:
        raise ServerError(404, "unknown_robot", f"robot {robot_id!r} is not registered and has no recordings here")
    return {"robot_id": robot_id, **rec.describe(robot), "episodes": listed}


DOWNLOAD = {200: {"description": "the MCAP file, or the LeRobot dataset as a tar", "content": {
    "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
    "application/x-tar": {"schema": {"type": "string", "format": "binary"}}}}}  # fmt: skip


@router.get("/robots/{robot_id}/episodes/{episode}", responses=DOWNLOAD | error_responses(401, 404, 409, 422))
async def episode(robot_id: str, episode: str, request: Request, format: str = "mcap"):
    """One episode: `?format=mcap` (the file, for Foxglove or `dmil plot --episode`) or `?format=lerobot` (a tar
    of a LeRobotDataset v3.0 directory, for `dmil import lerobot`)."""
    authorize(request, WHY)
    check_robot_id(robot_id)
    if format not in FORMATS:
        raise ServerError(422, "bad_format", f"format must be one of {list(FORMATS)}, not {format!r:.40}")
    rec = recorder(request)
    if rec.settings is None:
        raise ServerError(404, "unknown_episode", "this server records nothing")
    path = rec.store.path(robot_id, episode)
    name = f"{robot_id}-{episode}"
    if format == "mcap":
        return FileResponse(path, media_type="application/octet-stream", filename=f"{name}.mcap")
    data = await in_thread(lerobot_tar, path, name)
    return Response(data, media_type="application/x-tar",
                    headers={"Content-Disposition": f'attachment; filename="{name}.tar"'})  # fmt: skip


def lerobot_tar(path: Path, name: str) -> bytes:
    """The episode as a LeRobot dataset directory `name/`, tarred (409 when it holds no served act)."""
    try:
        recorded = read_episode(path)
    except FileNotFoundError:
        raise ServerError(404, "unknown_episode", f"episode {path.stem} was deleted meanwhile") from None
    if not len(recorded):
        raise ServerError(409, "no_frames", f"episode {path.stem} holds only refused queries: no LeRobot frames")
    buf = io.BytesIO()
    with tempfile.TemporaryDirectory() as tmp:
        write_lerobot([recorded], Path(tmp) / name)
        with tarfile.open(fileobj=buf, mode="w") as tar:
            tar.add(Path(tmp) / name, arcname=name)
    return buf.getvalue()
