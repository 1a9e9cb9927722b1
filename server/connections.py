"""Connection limits for the HTTP server: a header timeout, a connection cap, quiet accept errors.

uvicorn has a keep-alive timeout (idle connections between requests) but no timeout for a
request head that never finishes (``GET / HTTP/1.1`` and then nothing), and no cap on open
connections: a few hundred half-sent requests used to hold file descriptors until the
process ran out, and asyncio then logged every failed ``accept()`` with a traceback.

:class:`GuardedH11Protocol` is uvicorn's own h11 protocol with two additions:

- **header timeout**: a connection that has not sent a complete request head within
  ``header_timeout_s`` of connecting (or of its last response) is closed;
- **connection cap**: past ``max_connections`` open connections (WebSockets included), a new
  one is answered ``503`` with ``Retry-After`` and closed at once, so descriptors are never
  exhausted and the sockets already open (the operator's) keep working.

:func:`quiet_accept_errors` makes the loop log "out of system resource" accept errors once a
minute with a count, instead of a traceback each time.
"""

from __future__ import annotations

import asyncio
import logging
import resource
import time
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

log = logging.getLogger(__name__)

HEADER_TIMEOUT_S = 10.0
_BUSY_BODY = b'{"detail":"too many open connections; retry"}'
BUSY = (b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\nretry-after: 5\r\n"
        b"connection: close\r\ncontent-length: " + str(len(_BUSY_BODY)).encode() + b"\r\n\r\n" + _BUSY_BODY)


def default_max_connections() -> int:
    """Half the open-files limit (the rest is for recordings, SQLite, Zenoh), at most 1,000."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY:
        return 1000
    return max(16, min(1000, soft // 2))


def guarded_protocol(max_connections: int, header_timeout_s: float = HEADER_TIMEOUT_S) -> type[H11Protocol]:
    """An :class:`H11Protocol` subclass with these limits (uvicorn's ``http=`` takes a class)."""

    class GuardedH11Protocol(H11Protocol):
        """uvicorn's h11 protocol with a request-head timeout and a connection cap."""

        _header_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            if len(self.connections) > max_connections:
                transport.write(BUSY)
                transport.close()
                return
            self._arm_header_timer()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._arm_header_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
            super().connection_lost(exc)

        def _arm_header_timer(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
            self._header_timer = self.loop.call_later(header_timeout_s, self._header_timeout)

        def _header_timeout(self) -> None:
            """Still no complete request head: close (the transport of an upgraded WebSocket
            belongs to another protocol by now and is left alone)."""
            self._header_timer = None
            if self.transport.is_closing() or self.transport.get_protocol() is not self:
                return
            if self.conn.their_state is h11.IDLE:
                self.transport.close()

    return GuardedH11Protocol


class _AcceptErrorLog:
    """A loop exception handler that rate-limits accept() resource errors, else delegates."""

    def __init__(self, previous: Any, every_s: float = 60.0) -> None:
        self.previous = previous
        self.every_s = every_s
        self.last = -float("inf")
        self.count = 0

    def __call__(self, loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        if "accept" not in str(context.get("message", "")):
            if self.previous is not None:
                self.previous(loop, context)
            else:
                loop.default_exception_handler(context)
            return
        self.count += 1
        now = time.monotonic()
        if now - self.last >= self.every_s:
            log.error("%s: %s (%d time(s) since the last report; more connections than the open-files limit)",
                      context.get("message"), context.get("exception"), self.count)
            self.last, self.count = now, 0


def quiet_accept_errors(loop: asyncio.AbstractEventLoop) -> None:
    """Install the rate-limited accept-error log on ``loop`` (once)."""
    current = loop.get_exception_handler()
    if not isinstance(current, _AcceptErrorLog):
        loop.set_exception_handler(_AcceptErrorLog(current))
