"""``GET /api/health``: is the server up, is Zenoh open, is recording available."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Request

from server.catalog import jobs as J
from server.routes import services_of

router = APIRouter(prefix="/api/health", tags=["health"])


@router.get("")
def health(request: Request) -> dict[str, Any]:
    """Liveness and the state of the server's parts."""
    s = services_of(request)
    return {
        "ok": s.bridge.session is not None,
        "uptime_s": round(time.time() - s.started_at, 3),
        "zenoh": {"open": s.bridge.session is not None, "listen": s.settings.zenoh.listen,
                  "connect": s.settings.zenoh.connect},
        "recording": {"active": sum(1 for r in s.bridge.list_robots() if s.recorder.status(r.robot_id) is not None)},
        "jobs": {status: len(J.list_jobs(s.catalog, status=status, limit=1000)) for status in ("queued", "running")},
        "robots": sum(1 for r in s.bridge.list_robots() if r.alive),
        "data_dir": str(s.paths.root),
        "recovered": s.recovered,
    }
