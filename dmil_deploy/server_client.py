"""The operator's side of the protocol over HTTP (docs/protocol.md): `ServerClient` registers, adapts, stops,
resumes, rolls back, records and deletes robots (the bearer token for each change). Standard library and numpy only:
a robot computer imports it (`dmil_deploy.client` re-exports it)."""

from __future__ import annotations

import json
import urllib.error
import urllib.parse
import urllib.request
from typing import Any

import numpy as np


class HTTPError(RuntimeError):
    def __init__(self, status: int, code: str, detail: str) -> None:
        super().__init__(f"HTTP {status} {code}: {detail}")
        self.status, self.code, self.detail = status, code, detail


class ServerClient:
    """register / adapt / stop / resume / rollback / delete over HTTP (the bearer token for each change)."""

    def __init__(self, url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 300.0) -> None:
        self.url, self.token, self.timeout = url.rstrip("/"), token, timeout

    @staticmethod
    def _robot(robot_id: str) -> str:
        return "/robots/" + urllib.parse.quote(robot_id, safe="")

    def _call(self, method: str, path: str, body: Any = None, content_type: str = "application/json") -> Any:
        """JSON `body` (or bytes already encoded as `content_type`) -> the decoded JSON answer; HTTPError else."""
        data = body if isinstance(body, bytes) else None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method=method)
        if data is not None:
            req.add_header("Content-Type", content_type)
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                return json.loads(resp.read() or b"null")
        except urllib.error.HTTPError as err:
            try:
                payload = json.loads(err.read())
            except (json.JSONDecodeError, ValueError):
                payload = {}
            raise HTTPError(err.code, payload.get("error", "http_error"), payload.get("detail", str(err))) from None

    def register(self, robot_id: str, model: str | None = None) -> dict:
        return self._call("PUT", self._robot(robot_id), {"model": model} if model else {})

    def adapt(
        self, robot_id: str, demonstrations: list, model: str | None = None, settings: dict | None = None
    ) -> dict:
        demos = [
            {
                "observations": np.asarray(d[0] if isinstance(d, tuple) else d.observations).tolist(),
                "actions": np.asarray(d[1] if isinstance(d, tuple) else d.actions).tolist(),
            }
            for d in demonstrations
        ]
        body = {"robot_id": robot_id, "demonstrations": demos}
        if model:
            body["model"] = model
        if settings:
            body["settings"] = settings
        return self._call("POST", "/adapt", body)

    def adapt_file(self, robot_id: str, path: str, model: str | None = None, settings: dict | None = None) -> dict:
        """POST /adapt as a multipart upload of a demonstration file (.npz, .hdf5 or a LeRobot episode's .parquet;
        docs/protocol.md), as `curl -F file=@demo.npz` sends it."""
        import uuid
        from pathlib import Path

        file = Path(path)
        fields = {"robot_id": robot_id, **({"model": model} if model else {})}
        if settings:
            fields["settings"] = json.dumps(settings)
        boundary = uuid.uuid4().hex
        parts = [
            f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode()
            for name, value in fields.items()
        ]
        filename = file.name.replace('"', "_")
        head = (
            f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="{filename}"\r\n'
            "Content-Type: application/octet-stream\r\n\r\n"
        )
        body = b"".join(parts) + head.encode() + file.read_bytes() + f"\r\n--{boundary}--\r\n".encode()
        return self._call("POST", "/adapt", body, f"multipart/form-data; boundary={boundary}")

    def robot(self, robot_id: str) -> dict:
        return self._call("GET", self._robot(robot_id))

    def models(self) -> list[dict]:
        """The served models' metadata (KServe v2 style; `parameters` holds the embodiment, layout and bounds)."""
        return self._call("GET", "/v2/models")["models"]

    def check_embodiment(self, embodiment: str, model: str | None = None, robot_id: str | None = None) -> None:
        """Refuse (EmbodimentMismatch) to drive a robot with a model made for other observations. The model checked
        is the one that will drive it: the model `robot_id` is bound to, once it is registered; else `model`; else
        the only one served. With several served and neither named there is nothing to check against, and the
        check refuses (ValueError) rather than pass unchecked."""
        from dmil_deploy.embodiments import check_robot

        bound = self._bound_model(robot_id)
        if bound is not None and model is not None and model != bound:
            raise ValueError(f"robot {robot_id!r} is bound to model {bound!r}, not {model!r}")
        model = bound or model
        models = self.models()
        chosen = [m for m in models if m["name"] == model] if model else models
        names = [m["name"] for m in models]
        if not chosen:
            raise ValueError(f"the server serves no model {model!r} (it serves {names})")
        if len(chosen) > 1:
            raise ValueError(
                f"the server serves {len(chosen)} models ({names}): name the model or the robot, so that the check is "
                "against the one that drives it"
            )
        check_robot(chosen[0]["parameters"], embodiment)

    def _bound_model(self, robot_id: str | None) -> str | None:
        """The model a registered robot is bound to; None for no robot or one not registered yet."""
        if robot_id is None:
            return None
        try:
            return self.robot(robot_id)["model"]
        except HTTPError as err:
            if err.status == 404:
                return None
            raise

    def robots(self) -> list[dict]:
        """Every robot this server holds, those set aside at start-up (state "failed") included."""
        return self._call("GET", "/robots")["robots"]

    def spec(self, robot_id: str) -> dict:
        """The robot's spec (dims, bounds, observation range and limits, hold action, version)."""
        return self._call("GET", self._robot(robot_id) + "/spec")

    def stop(self, robot_id: str) -> dict:
        return self._call("POST", self._robot(robot_id) + "/stop", {})

    def resume(self, robot_id: str) -> dict:
        return self._call("POST", self._robot(robot_id) + "/resume", {})

    def rollback(self, robot_id: str, version: int) -> dict:
        return self._call("POST", self._robot(robot_id) + "/rollback", {"version": version})

    def delete(self, robot_id: str) -> dict:
        return self._call("DELETE", self._robot(robot_id))

    def record(self, robot_id: str, on: bool = True) -> dict:
        """Turn the server's flight recorder on or off for the robot (docs/deployment.md, Recording)."""
        return self._call("POST", self._robot(robot_id) + "/record", {"on": on})

    def episodes(self, robot_id: str) -> list[dict]:
        """The robot's recorded episodes, oldest first."""
        return self._call("GET", self._robot(robot_id) + "/episodes")["episodes"]

    def ready(self) -> bool:
        try:
            return bool(self._call("GET", "/v2/health/ready").get("ready"))
        except (HTTPError, OSError):
            return False
