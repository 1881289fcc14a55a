"""The server's one error: an HTTP status, a machine-readable code and a human detail (docs/protocol.md lists the
codes). The service layer raises it, the routes answer it as JSON {error, detail}."""

from __future__ import annotations

from dmil_deploy.settings import InputError


class ServerError(Exception):
    """An error with an HTTP status and a machine-readable code."""

    def __init__(self, status: int, code: str, detail: str) -> None:
        super().__init__(detail)
        self.status, self.code, self.detail = status, code, detail


def bad(code: str, detail: str) -> ServerError:
    """A 422: the request is well formed but its content is not valid."""
    return ServerError(422, code, detail)


def refused(err: InputError) -> ServerError:
    """A library InputError (a bad demonstration, a setting out of bounds, a diverged adaptation) as a 422."""
    return ServerError(422, err.code, err.detail)
