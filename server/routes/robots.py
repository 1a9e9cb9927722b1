"""``/api/robots``: the agents discovered by liveliness, with status, last seen and State."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Request
from pydantic import BaseModel

from server.routes import check_robot_id, services_of
from server.routes.models import ControlView, RecordingStatus

router = APIRouter(prefix="/api/robots", tags=["robots"])


class LastFrame(BaseModel):
    seq: int
    capture_ns: int
    received_ns: int
    width: int
    height: int
    applied: dict[str, Any]
    """The command applied at capture (seq, linear, angular, mode)."""


class RobotView(BaseModel):
    """An agent as the bridge knows it, with who drives it and whether it records."""

    robot_id: str
    alive: bool
    first_seen: float
    last_seen: float
    alive_since: float | None
    frames: int
    last_frame: LastFrame | None
    state: dict[str, Any] | None
    """The agent's last State (``docs/architecture.md``, wire protocol)."""
    state_age_s: float | None
    control: ControlView | None
    recording: RecordingStatus | None
    viewers: int
    recording_ended: dict[str, Any] | None
    """The last recording the server ended by itself (robot lost, disk full): why, and its row."""


def robot_summary(s: Any, robot: Any) -> dict[str, Any]:
    """A robot's entry: what the bridge knows plus who drives it and whether it records."""
    out: dict[str, Any] = robot.to_dict()
    ch = s.control.channels.get(robot.robot_id)
    out["control"] = None if ch is None else ch.snapshot()
    out["recording"] = s.recorder.status(robot.robot_id)
    out["viewers"] = s.live_viewers.get(robot.robot_id, 0)
    # The last recording the server ended by itself (robot lost, disk full): why, and its row.
    out["recording_ended"] = s.recording_ended.get(robot.robot_id)
    return out


@router.get("", response_model=list[RobotView])
def list_robots(request: Request) -> list[dict[str, Any]]:
    """Every agent seen since the server started; ``alive`` says whether it is there now."""
    s = services_of(request)
    return [robot_summary(s, r) for r in s.bridge.list_robots()]


@router.get("/{robot_id}", response_model=RobotView)
def get_robot(robot_id: str, request: Request) -> dict[str, Any]:
    """One agent's status."""
    s = services_of(request)
    robot = s.bridge.robot(check_robot_id(robot_id), create=False)
    if robot is None:
        raise HTTPException(404, f"no robot {robot_id!r} seen")
    return robot_summary(s, robot)
