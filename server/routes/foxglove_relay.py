"""Foxglove live: ``/ws/foxglove/{robot_id}``, the signed-in door to the foxglove-sdk server.

A Foxglove client (the Foxglove app, Lichtblick, a script) connects here with the Foxglove
WebSocket subprotocol (``foxglove.sdk.v1``, or ``foxglove.websocket.v1``, the same protocol
under its older name). The auth middleware has signed it in like any socket (session cookie,
bearer token, or ``?token=`` since Foxglove clients cannot set headers); it counts against the
user's socket cap; revoking its token closes it. The handler then opens a connection to
:class:`server.foxglove_live.FoxgloveLive`'s loopback server and relays frames both ways:

- server to client: everything, except that ``advertise`` lists only this robot's channels
  (the channels' ``robot_id`` metadata) and ``unadvertise`` only the ones it advertised;
- client to server: ``subscribe`` (to channels advertised here only) and ``unsubscribe``;
  nothing else, since steerlab advertises no client-side capability (no publishing, no
  parameters, no services): a Foxglove user watches, steering stays in the web UI.

``GET /api/foxglove`` says whether the relay is on and how to connect.
"""

from __future__ import annotations

import asyncio
import json
import logging
from typing import Any

from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect

from server.foxglove_live import HOST, ROBOT_KEY, SUBPROTOCOLS, UPSTREAM_SUBPROTOCOL
from server.routes import admit_robot_socket, release_robot_socket, services_of
from server.routes.models import Open

log = logging.getLogger(__name__)

router = APIRouter(prefix="/api/foxglove", tags=["foxglove"])
ws_router = APIRouter(tags=["foxglove"])

OFF_CLOSE = 1008
OFF_REASON = "Foxglove live is off: start the server with --foxglove"
CLIENT_OPS = {"subscribe", "unsubscribe"}
UPSTREAM_MAX_SIZE = 16 * 1024 * 1024  # one message: a frame's depth image is ~115 kB


class FoxgloveStatus(Open):
    """Whether the relay is on and how to connect; when on, the live server's counters too."""

    enabled: bool
    path: str
    """The socket to open, ``/ws/foxglove/{robot_id}``."""
    query: str
    """How to pass a token (Foxglove clients cannot set headers)."""


@router.get("", response_model=FoxgloveStatus)
def foxglove_status(request: Request) -> dict[str, Any]:
    """Whether Foxglove live is on, the socket path to open, and its counters."""
    live = services_of(request).foxglove
    base = {"path": "/ws/foxglove/{robot_id}", "query": "token=<token>"}
    if live is None:
        return {"enabled": False, **base, "hint": OFF_REASON}
    return {**live.status(), **base}


def pick_subprotocol(offered: list[str]) -> str | None:
    """The client's first offered subprotocol that we speak, else None."""
    for name in offered:
        if name in SUBPROTOCOLS:
            return name
    return None


def filter_advertise(text: str, robot_id: str, advertised: set[int]) -> str | None:
    """The upstream text message to pass on for ``robot_id`` (None: drop it).

    ``advertised`` collects the channel ids this client has been shown.
    """
    try:
        msg = json.loads(text)
    except ValueError:
        return None
    op = msg.get("op") if isinstance(msg, dict) else None
    if op == "advertise":
        keep = [c for c in msg.get("channels", []) if (c.get("metadata") or {}).get(ROBOT_KEY) == robot_id]
        if not keep:
            return None
        advertised.update(int(c["id"]) for c in keep)
        return json.dumps({**msg, "channels": keep}, separators=(",", ":"))
    if op == "unadvertise":
        ids = [i for i in msg.get("channelIds", []) if i in advertised]
        if not ids:
            return None
        advertised.difference_update(ids)
        return json.dumps({**msg, "channelIds": ids}, separators=(",", ":"))
    return text


def filter_client(text: str, advertised: set[int]) -> str | None:
    """A client text message to pass upstream (None: drop it): subscriptions to the channels
    this client was shown, and unsubscriptions."""
    try:
        msg = json.loads(text)
    except ValueError:
        return None
    if not isinstance(msg, dict) or msg.get("op") not in CLIENT_OPS:
        return None
    if msg["op"] == "subscribe":
        subs = msg.get("subscriptions")
        if not isinstance(subs, list):
            return None
        keep = [s for s in subs if isinstance(s, dict) and isinstance(s.get("channelId"), int)
                and s["channelId"] in advertised]
        if not keep:
            return None
        return json.dumps({**msg, "subscriptions": keep}, separators=(",", ":"))
    return text


@ws_router.websocket("/ws/foxglove/{robot_id}")
async def foxglove_socket(ws: WebSocket, robot_id: str) -> None:
    """Relay one Foxglove client to the SDK server, showing it robot ``robot_id`` only."""
    services = getattr(ws.app.state, "services", None)
    if services is not None and services.foxglove is None:
        await ws.close(code=OFF_CLOSE, reason=OFF_REASON)
        return
    offered = [p.strip() for p in ws.headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
    subprotocol = pick_subprotocol(offered)
    if subprotocol is None:
        await ws.close(code=1002, reason=f"speak one of {', '.join(SUBPROTOCOLS)}")
        return
    services = await admit_robot_socket(ws, robot_id, subprotocol=subprotocol)
    if services is None:
        return
    try:
        await _relay(ws, robot_id, services.foxglove.port)
    finally:
        release_robot_socket(ws, services)


async def _relay(ws: WebSocket, robot_id: str, port: int) -> None:
    from websockets.asyncio.client import connect
    from websockets.exceptions import WebSocketException

    advertised: set[int] = set()
    try:
        upstream = await connect(f"ws://{HOST}:{port}", subprotocols=[UPSTREAM_SUBPROTOCOL],  # type: ignore[list-item]
                                 max_size=UPSTREAM_MAX_SIZE, compression=None, open_timeout=5)
    except (OSError, WebSocketException, asyncio.TimeoutError) as exc:
        log.warning("Foxglove relay: SDK server unreachable: %s", exc)
        await ws.close(code=1011, reason="Foxglove live is unavailable")
        return

    async def down() -> None:  # SDK server -> client
        async for msg in upstream:
            if isinstance(msg, str):
                out = filter_advertise(msg, robot_id, advertised)
                if out is not None:
                    await ws.send_text(out)
            else:
                await ws.send_bytes(msg)

    async def up() -> None:  # client -> SDK server
        while True:
            msg = await ws.receive()
            if msg.get("type") == "websocket.disconnect":
                return
            text = msg.get("text")
            if text is not None:
                out = filter_client(text, advertised)
                if out is not None:
                    await upstream.send(out)

    tasks = [asyncio.ensure_future(down()), asyncio.ensure_future(up())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        results = await asyncio.gather(*tasks, return_exceptions=True)
        await upstream.close()
        for r in results:
            if isinstance(r, Exception) and not isinstance(r, (WebSocketDisconnect, WebSocketException, RuntimeError,
                                                               OSError)):
                log.warning("Foxglove relay of %s ended: %r", robot_id, r)
        try:
            await ws.close()
        except (RuntimeError, WebSocketDisconnect):
            pass  # the client is gone already
