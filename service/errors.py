"""Every error a client can act on: one base class, `AlvaError`, and its subclasses.

The one handler in service/app.py turns any of them into `{"detail": ...}` (the `ErrorOut`
schema of service/schemas.py, which the OpenAPI docs show) with the class's status code, and
the instance's `headers` (e.g. `Retry-After`) when it has them.
"""

from __future__ import annotations


class AlvaError(Exception):
    """An error a client can act on: `detail` names the field and the fix."""

    status_code = 400

    def __init__(self, detail: str, headers: dict[str, str] | None = None):
        super().__init__(detail)
        self.detail = detail
        self.headers = headers


class InvalidTrajectory(AlvaError):
    """Malformed or inconsistent input: counts, frames, instruction, actions, options."""

    status_code = 422


class IdempotencyMismatch(AlvaError):
    """An `Idempotency-Key` sent again with a different request."""

    status_code = 422


class PayloadTooLarge(AlvaError):
    status_code = 413


class UnsupportedMediaType(AlvaError):
    status_code = 415


class Unauthorized(AlvaError):
    status_code = 401


class NotFound(AlvaError):
    status_code = 404


class NotReady(AlvaError):
    """A referenced assessment has no complete set of Stage-1 summaries (yet, or ever)."""

    status_code = 409


class StreamConflict(AlvaError):
    """The stream is closed, was not opened as one, or changed during the request."""

    status_code = 409


class StreamExpired(AlvaError):
    """The stream had no append for ALVA_STREAM_IDLE_S: it ended `failed`; open a new one."""

    status_code = 410


class TooManyStreams(AlvaError):
    """ALVA_MAX_OPEN_STREAMS are open: retry after `retry_after_s`, when the oldest may expire."""

    status_code = 429

    def __init__(self, detail: str, retry_after_s: int):
        super().__init__(detail, headers={"Retry-After": str(retry_after_s)})


class DecodeBusy(AlvaError):
    """This API process is decoding as many pixels as ALVA_MAX_DECODE_PIXELS allows: retry soon."""

    status_code = 503
    retry_after_s = 1

    def __init__(self, detail: str):
        super().__init__(detail, headers={"Retry-After": str(self.retry_after_s)})


class QueueUnavailable(AlvaError):
    """Redis cannot be reached: nothing was written, the client may retry."""

    status_code = 503
