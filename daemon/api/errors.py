"""The API's one error family: a request the daemon refuses, by the HTTP status it answers
with; the web pages raise the same when the API they ask refuses."""

from __future__ import annotations

from mocapbench.motion import MocapbenchError


class ApiError(MocapbenchError):
    """A request the daemon refuses; ``status`` is the HTTP status the API answers with."""

    status = 400

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        if status is not None:
            self.status = status


class NotFound(ApiError):
    status = 404


class Conflict(ApiError):
    status = 409


class Unavailable(ApiError):
    status = 503


def api_error(message: str, status: int) -> ApiError:
    """The ApiError subclass of ``status`` (an error that crossed a process boundary)."""
    for kind in (NotFound, Conflict, Unavailable):
        if kind.status == status:
            return kind(message)
    return ApiError(message, status)
