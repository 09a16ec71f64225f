"""A pure ASGI middleware guarding request bodies: 413 over ALVA_MAX_UPLOAD_BYTES, 408 when the
body does not arrive in time, and one log line (no traceback) when the client goes away.

The size is checked from Content-Length up front and counted as the bytes arrive, so a chunked
upload without a length cannot get past it. The body's deadline is ALVA_BODY_TIMEOUT_S from the
first read plus one second per ALVA_BODY_MIN_RATE bytes received: a large upload gets the time
its size needs, a client dribbling bytes or sending fewer than its Content-Length does not.

A refusal raised from `receive()` may be caught or wrapped on its way up (FastAPI turns any error
while it reads a JSON body into a 400), so this middleware, not the route, answers it: once the
body is refused, whatever the app sends instead is replaced by the refusal's `{"detail"}`.
The head of a request (line and headers) is timed by the HTTP protocol: service/http_protocol.py.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time

from starlette.requests import ClientDisconnect
from starlette.types import Receive, Scope, Send

log = logging.getLogger("alva.api")


class BodyRefused(Exception):
    def __init__(self, status: int, detail: str):
        super().__init__(detail)
        self.status, self.detail = status, detail


class BodyLimits:
    def __init__(self, app, max_bytes: int, timeout_s: float, min_rate: int):
        self.app = app
        self.max_bytes, self.timeout_s, self.min_rate = max_bytes, timeout_s, min_rate

    def _too_large(self) -> BodyRefused:
        return BodyRefused(
            413,
            f"request body over the limit of {self.max_bytes} bytes (ALVA_MAX_UPLOAD_BYTES); "
            "send fewer or smaller frames",
        )

    def _too_slow(self, received: int, length: bytes | None) -> BodyRefused:
        expected = f" of the {length.decode()} its Content-Length announced" if length else ""
        return BodyRefused(
            408,
            f"request body incomplete: {received} bytes{expected} arrived within the "
            f"{self.timeout_s:g} s allowed (ALVA_BODY_TIMEOUT_S, ALVA_BODY_MIN_RATE); send it faster",
        )

    @staticmethod
    async def _answer(send, refusal: BodyRefused) -> None:
        body = json.dumps({"detail": refusal.detail}).encode()
        # `connection: close`: the rest of the body is never read, so the connection cannot be reused.
        await send(
            {
                "type": "http.response.start",
                "status": refusal.status,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            return await self._answer(send, self._too_large())
        received = 0
        body_done = False
        began: float | None = None
        refusal: BodyRefused | None = None
        app_started = False

        async def guarded_receive():
            nonlocal received, body_done, began, refusal
            if refusal is not None:
                raise refusal
            if body_done:  # later reads wait for a disconnect, which has no deadline
                return await receive()
            if began is None:
                began = time.monotonic()
            left = began + self.timeout_s + received / self.min_rate - time.monotonic()
            try:
                message = await asyncio.wait_for(receive(), timeout=max(left, 0.0))
            except TimeoutError:
                refusal = self._too_slow(received, length)
                raise refusal from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                body_done = not message.get("more_body", False)
                if received > self.max_bytes:
                    refusal = self._too_large()
                    raise refusal
            return message

        async def guarded_send(message):
            nonlocal app_started
            if refusal is not None and not app_started:
                return  # the refusal is answered below, whatever the app made of it
            app_started = app_started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, guarded_receive, guarded_send)
        except ClientDisconnect:
            log.info(
                "client disconnected during %s %s after %d body bytes; nothing was stored",
                scope["method"],
                scope["path"],
                received,
            )
            return
        except Exception:
            if refusal is None:
                raise
        if refusal is not None and not app_started:
            log.info(
                "refused %s %s with %d after %d body bytes: %s",
                scope["method"],
                scope["path"],
                refusal.status,
                received,
                refusal.detail,
            )
            await self._answer(send, refusal)
