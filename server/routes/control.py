"""Teleoperation endpoints: the control WebSocket, lease status and a REST emergency stop.

``/ws/control/{robot_id}?name=<operator>`` speaks JSON messages both ways; see
``docs/server.md`` for the message list. Outgoing messages go through a bounded queue
drained by a writer task, so a slow browser never stalls the control loop.
"""

from __future__ import annotations

import asyncio
import json
import logging
from typing import Any

from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect

from server.routes import admit_robot_socket, check_robot_id, release_robot_socket, services_of
from server.routes.models import ControlView

log = logging.getLogger(__name__)

router = APIRouter(prefix="/api/control", tags=["control"])
ws_router = APIRouter(tags=["control"])

OUTBOX = 256
MAX_MESSAGE = 4096  # characters; control messages are ~100 (uvicorn caps frames at ws_max_size too)


@router.get("/{robot_id}", response_model=ControlView)
def control_status(robot_id: str, request: Request) -> dict[str, Any]:
    """Steering level, going/stopped, the last command seq and who holds the lease."""
    return services_of(request).control.status(check_robot_id(robot_id))


@router.post("/{robot_id}/estop", response_model=ControlView)
def estop(robot_id: str, request: Request) -> dict[str, Any]:
    """Emergency stop: works whoever holds the lease, and without one."""
    return services_of(request).control.estop(check_robot_id(robot_id))


async def _writer(ws: WebSocket, outbox: asyncio.Queue[dict[str, Any]]) -> None:
    while True:
        msg = await outbox.get()
        await ws.send_text(json.dumps(msg, separators=(",", ":")))


@ws_router.websocket("/ws/control/{robot_id}")
async def control_socket(ws: WebSocket, robot_id: str, name: str = "operator") -> None:
    """One browser's control channel to ``robot_id`` (operator or viewer)."""
    services = await admit_robot_socket(ws, robot_id)
    if services is None:
        return
    hub = services.control
    outbox: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=OUTBOX)

    def post(msg: dict[str, Any]) -> None:
        try:
            outbox.put_nowait(msg)
        except asyncio.QueueFull:
            log.debug("control outbox of %s full: dropping a %s message", robot_id, msg.get("type"))

    from server.auth import principal_from

    client = hub.join(robot_id, name, post, can_drive=principal_from(ws).can("operator"))
    writer = asyncio.create_task(_writer(ws, outbox))
    try:
        while True:
            frame = await ws.receive()
            if frame["type"] == "websocket.disconnect":
                break
            text = frame.get("text")
            if text is None:  # a binary frame: this socket speaks JSON text only
                await ws.close(code=1003)
                break
            if len(text) > MAX_MESSAGE:
                await ws.close(code=1009)
                break
            try:
                msg = json.loads(text)
            except (json.JSONDecodeError, RecursionError):
                post({"type": "error", "message": "not JSON"})
                continue
            if not isinstance(msg, dict):
                post({"type": "error", "message": "expected a JSON object"})
                continue
            hub.handle(robot_id, client, msg)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.leave(robot_id, client)
        writer.cancel()
        release_robot_socket(ws, services)
