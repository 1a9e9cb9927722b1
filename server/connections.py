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

**Accepting in small batches.** asyncio accepts up to ``backlog`` connections in one callback,
and each costs a transport, a protocol and a parse in the same loop iteration: 1,100 half-sent
requests arriving at once made iterations of 2,000 callbacks, and the operator's commands,
already read by the kernel, waited behind all of them (control p99 45 ms). uvicorn's
``backlog`` is therefore :data:`ACCEPT_BATCH` (asyncio uses it as the batch size too), and
:func:`widen_listen_backlog` sets the kernel's queue back to :data:`LISTEN_BACKLOG` once the
server listens, so a burst waits in the kernel instead of being refused, and the loop takes
at most :data:`ACCEPT_BATCH` of it between two looks at the sockets already open.
"""

from __future__ import annotations

import asyncio
import logging
import os
import resource
import socket
import time
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

log = logging.getLogger(__name__)

HEADER_TIMEOUT_S = 10.0
ACCEPT_BATCH = 16  # connections accepted per loop iteration
LISTEN_BACKLOG = 2048  # connections the kernel holds for us meanwhile (uvicorn's default)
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
        _refused = False

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            if len(self.connections) >= max_connections:
                # Refused before any per-connection set-up: an attack past the cap costs a
                # write and a close each, and leaves no state to clean up.
                self._refused = True
                transport.write(BUSY)
                transport.close()
                return
            super().connection_made(transport)
            self._arm_header_timer()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._arm_header_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            if self._refused:  # closed before reading anything: nothing of it to clean up
                return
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


def widen_listen_backlog(servers: list[asyncio.Server], backlog: int = LISTEN_BACKLOG) -> None:
    """Give the listening sockets of ``servers`` a kernel queue of ``backlog`` connections.

    asyncio calls ``listen(backlog)`` with the same number it uses as its accept batch; a
    second ``listen`` (on a duplicate of the descriptor: the same socket) changes only the
    kernel's queue, not the batch."""
    for server in servers:
        for sock in server.sockets:
            dup = socket.socket(fileno=os.dup(sock.fileno()))
            try:
                dup.listen(backlog)
            finally:
                dup.close()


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
