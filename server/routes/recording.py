"""``/api/recording``: start, stop and watch the recording of a robot's stream (MCAP)."""

from __future__ import annotations

import asyncio
import platform
from typing import Any

from fastapi import APIRouter, HTTPException, Request
from pydantic import BaseModel, Field

from server.routes import check_robot_id, services_of
from server.routes.body import Body
from server.routes.models import RecordingStatus, SessionView

router = APIRouter(prefix="/api/recording", tags=["recording"])


class StartRequest(Body):
    """Who records, and notes to keep in the session's metadata."""

    operator: str = Field(default="operator", max_length=64)
    notes: str = Field(default="", max_length=2000)


class Started(BaseModel):
    session_id: str
    status: RecordingStatus | None


@router.get("", response_model=dict[str, RecordingStatus | None])
def all_status(request: Request) -> dict[str, Any]:
    """Recording status of every known robot (``null`` when not recording)."""
    s = services_of(request)
    return {r.robot_id: s.recorder.status(r.robot_id) for r in s.bridge.list_robots()}


@router.get("/{robot_id}", response_model=RecordingStatus | None)
def status(robot_id: str, request: Request) -> dict[str, Any] | None:
    """Elapsed time, frames, bytes and frames lost of the running recording, or null."""
    s = services_of(request)
    return s.recorder.status(check_robot_id(robot_id))


@router.get("/{robot_id}/sessions", response_model=list[SessionView])
def recent_sessions(robot_id: str, request: Request, limit: int = 10) -> list[dict[str, Any]]:
    """The robot's latest sessions from the catalog, newest first (the Drive page's list)."""
    from server.catalog import sessions as catalog_sessions

    s = services_of(request)
    rows = catalog_sessions.list_sessions(s.catalog, robot_id=check_robot_id(robot_id), limit=max(1, min(limit, 100)))
    return [r.to_dict() for r in rows]


@router.post("/{robot_id}/start", response_model=Started)
async def start(robot_id: str, body: StartRequest, request: Request) -> dict[str, Any]:
    """Start recording ``robot_id``; 409 if it already records."""
    s = services_of(request)
    robot_id = check_robot_id(robot_id)
    if s.recorder.status(robot_id) is not None:
        raise HTTPException(409, f"{robot_id} is already recording")
    robot = s.bridge.robot(robot_id, create=False)
    world = (robot.state.world if robot is not None and robot.state is not None else None) or {}
    metadata = {
        "operator": body.operator,
        "notes": body.notes,
        "world": str(world.get("preset", "")) if isinstance(world, dict) else "",
        "seed": str(world.get("seed", "")) if isinstance(world, dict) else "",
        "software_version": request.app.version,
        "host": platform.node(),
    }
    try:
        sid = await asyncio.to_thread(s.recorder.start, robot_id, metadata)
    except RuntimeError as exc:  # AlreadyRecording and other RecordingErrors
        raise HTTPException(409, str(exc)) from None
    return {"session_id": sid, "status": s.recorder.status(robot_id)}


@router.post("/{robot_id}/stop", response_model=SessionView)
async def stop(robot_id: str, request: Request) -> dict[str, Any]:
    """Stop recording ``robot_id`` and return the final summary; 404 if it was not recording."""
    s = services_of(request)
    robot_id = check_robot_id(robot_id)
    from server.recording import NotRecording

    try:
        return await asyncio.to_thread(s.recorder.stop, robot_id)
    except NotRecording as exc:
        raise HTTPException(404, str(exc)) from None
