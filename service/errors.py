"""One error base class; one handler turns it into `{"detail": ...}` with its status code."""

from __future__ import annotations


class AlvaError(Exception):
    """An error a client can act on: `detail` names the field and the fix."""

    status_code = 400

    def __init__(self, detail: str):
        super().__init__(detail)
        self.detail = detail


class InvalidTrajectory(AlvaError):
    """Malformed or inconsistent input: counts, frames, instruction, actions, options."""

    status_code = 422


class PayloadTooLarge(AlvaError):
    status_code = 413


class UnsupportedMediaType(AlvaError):
    status_code = 415


class Unauthorized(AlvaError):
    status_code = 401


class NotFound(AlvaError):
    status_code = 404


class QueueUnavailable(AlvaError):
    """Redis cannot be reached: nothing was written, the client may retry."""

    status_code = 503
