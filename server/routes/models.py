"""Response models of the JSON routes: what the UI reads, described in the OpenAPI spec (``/docs``).

Only the shapes several routes share live here; a route's own models sit beside it.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel

JobStatus = Literal["queued", "running", "done", "failed", "cancelled"]


class JobView(BaseModel):
    """A row of the job queue (``server/catalog/jobs.py``)."""

    id: int
    kind: str
    args: dict[str, Any]
    status: JobStatus
    run_id: str | None = None
    created_at: str
    started_at: str | None = None
    finished_at: str | None = None
    pid: int | None = None
    returncode: int | None = None
    cancel_requested: bool
    progress: dict[str, Any] | None = None
    error: str | None = None
    log_path: str | None = None
