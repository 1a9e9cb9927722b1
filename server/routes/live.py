"""Live frames: ``/ws/live/{robot_id}`` (one per viewer) and the newest frame over REST.

The socket sends only the newest frame each time (see :mod:`server.link.live` for the binary
format); query ``depth=0`` to receive color only.
"""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter, HTTPException, Request, Response, WebSocket, WebSocketDisconnect

from server.link.live import IN_FLIGHT, stream_latest
from server.routes import admit_robot_socket, check_robot_id, release_robot_socket, services_of

router = APIRouter(prefix="/api/live", tags=["live"])
ws_router = APIRouter(tags=["live"])


@router.get("/{robot_id}/color.jpg", response_class=Response)
def latest_color(robot_id: str, request: Request) -> Response:
    """The newest color frame as received (JPEG), with its seq and capture time in headers."""
    s = services_of(request)
    robot = s.bridge.robot(check_robot_id(robot_id), create=False)
    fs = None if robot is None else robot.latest.get()[1]
    if fs is None:
        raise HTTPException(404, f"no frame from {robot_id!r} yet")
    return Response(fs.color_jpeg, media_type="image/jpeg",
                    headers={"X-Frame-Seq": str(fs.seq), "X-Capture-Ns": str(fs.capture_ns), "Cache-Control": "no-store"})


@ws_router.websocket("/ws/live/{robot_id}")
async def live_socket(ws: WebSocket, robot_id: str, depth: int = 1, flow: int = 1) -> None:
    """Stream the robot's newest frames to one viewer until it disconnects.

    The viewer acknowledges each frame it has shown (``{"ack": seq}``); with ``flow=0`` the
    server sends without waiting for acks (for simple scripts that read continuously).
    """
    services: Any = await admit_robot_socket(ws, robot_id)
    if services is None:
        return
    robot = services.bridge.robot(robot_id)
    services.live_viewers[robot_id] = services.live_viewers.get(robot_id, 0) + 1
    credits = asyncio.BoundedSemaphore(IN_FLIGHT) if flow else None
    sender = asyncio.create_task(
        stream_latest(robot.latest, robot_id, services.depth, ws.send_bytes, bool(depth), credits=credits))
    try:
        while True:
            msg = await ws.receive()
            if msg.get("type") == "websocket.disconnect":
                break
            # Any text message is an ack of one shown frame; extra acks grant nothing.
            if credits is not None and msg.get("text") is not None:
                try:
                    credits.release()
                except ValueError:
                    pass
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        sender.cancel()
        await asyncio.gather(sender, return_exceptions=True)
        services.live_viewers[robot_id] = max(0, services.live_viewers.get(robot_id, 1) - 1)
        release_robot_socket(ws, services)
