"""uvicorn's HTTP protocols with a deadline on the request head (ALVA_HEADER_TIMEOUT_S).

uvicorn has no header read timeout (its keep-alive timer stops at the first byte received; see
uvicorn issue #157, "--timeout-request-start", still open), and an ASGI middleware runs only once
the head is complete, so a client sending its headers a byte at a time, or connecting and sending
nothing, held a connection forever. These subclasses arm a timer when a connection opens and
when a response ends; if it fires while no request is being handled (the next head is not
complete), the connection is closed, with a 408 if part of a head had arrived. Bodies have their
own deadline in service/limits.py.

`alva serve` passes one to uvicorn by import path (`http=`), so it also works with
`--processes N` (uvicorn's worker processes import it).
"""

from __future__ import annotations

import asyncio
import json
import logging
from typing import Any

from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from alva.settings import get_settings

log = logging.getLogger("alva.api")
_BODY = json.dumps({"detail": "request head (line and headers) not complete in time (ALVA_HEADER_TIMEOUT_S)"}).encode()
REQUEST_TIMEOUT = (
    b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\nconnection: close\r\n"
    b"content-length: " + str(len(_BODY)).encode() + b"\r\n\r\n" + _BODY
)


class HeadTimeoutMixin:
    """Closes a connection whose request head is not complete within `header_timeout_s`."""

    transport: asyncio.Transport
    loop: asyncio.AbstractEventLoop
    cycle: Any  # the base protocol's RequestResponseCycle (h11 and httptools each have their own class), or None

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.header_timeout_s = get_settings().header_timeout_s
        self._head_timer: asyncio.TimerHandle | None = None
        self._head_bytes = False  # part of a head arrived since the timer was armed

    def _waiting_for_head(self) -> bool:
        return self.cycle is None or self.cycle.response_complete

    def _arm_head_timer(self) -> None:
        self._cancel_head_timer()
        self._head_bytes = False
        self._head_timer = self.loop.call_later(self.header_timeout_s, self._head_timed_out)

    def _cancel_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_timed_out(self) -> None:
        self._head_timer = None
        if self.transport.is_closing() or not self._waiting_for_head():
            return  # a request is being handled: its body has the ASGI deadline, its response none
        if self._head_bytes:
            client = self.transport.get_extra_info("peername")
            log.info(
                "closed a connection from %s: request head not complete within %g s (ALVA_HEADER_TIMEOUT_S)",
                client,
                self.header_timeout_s,
            )
            self.transport.write(REQUEST_TIMEOUT)
        self.transport.close()

    def connection_made(self, transport) -> None:
        super().connection_made(transport)  # type: ignore[misc]
        self._arm_head_timer()

    def data_received(self, data: bytes) -> None:
        if self._waiting_for_head():
            self._head_bytes = True
        super().data_received(data)  # type: ignore[misc]

    def on_response_complete(self) -> None:
        super().on_response_complete()  # type: ignore[misc]
        if not self.transport.is_closing():
            self._arm_head_timer()  # the next request's head (uvicorn's keep-alive timer stops at its first byte)

    def connection_lost(self, exc) -> None:
        self._cancel_head_timer()
        super().connection_lost(exc)  # type: ignore[misc]


class HttpToolsHeadTimeout(HeadTimeoutMixin, HttpToolsProtocol):
    pass


class H11HeadTimeout(HeadTimeoutMixin, H11Protocol):
    pass


def protocol_path() -> str:
    """The import path to give uvicorn's `http=`: httptools when installed (uvicorn's own choice), else h11."""
    try:
        import httptools  # noqa: F401
    except ImportError:
        return "service.http_protocol:H11HeadTimeout"
    return "service.http_protocol:HttpToolsHeadTimeout"
