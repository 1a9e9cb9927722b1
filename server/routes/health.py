"""``/api/health``: liveness and the state of the server's parts."""

from __future__ import annotations

import time

from fastapi import APIRouter
from pydantic import BaseModel

from server.catalog import jobs as J
from server.routes import ServicesDep

router = APIRouter(prefix="/api/health", tags=["health"])


class ZenohHealth(BaseModel):
    open: bool
    listen: list[str]
    connect: list[str]


class RecordingHealth(BaseModel):
    active: int
    """Recordings running now."""


class JobsHealth(BaseModel):
    queued: int
    running: int


class Health(BaseModel):
    ok: bool
    """The Zenoh session is open: the server can reach robots."""
    uptime_s: float
    zenoh: ZenohHealth
    recording: RecordingHealth
    jobs: JobsHealth
    robots: int
    """Robots whose liveliness token is present."""
    data_dir: str
    recovered: list[str]
    """Recordings a crash left unfinished, recovered at this start."""


@router.get("")
def health(s: ServicesDep) -> Health:
    """Liveness and the state of the server's parts."""
    robots = s.bridge.list_robots()
    return Health(
        ok=s.bridge.session is not None,
        uptime_s=round(time.time() - s.started_at, 3),
        zenoh=ZenohHealth(open=s.bridge.session is not None, listen=s.settings.zenoh.listen, connect=s.settings.zenoh.connect),
        recording=RecordingHealth(active=sum(1 for r in robots if s.recorder.status(r.robot_id) is not None)),
        jobs=JobsHealth(**{status: len(J.list_jobs(s.catalog, status=status, limit=1000)) for status in ("queued", "running")}),
        robots=sum(1 for r in robots if r.alive),
        data_dir=str(s.paths.root),
        recovered=list(s.recovered),
    )
