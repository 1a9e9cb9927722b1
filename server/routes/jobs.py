"""The job queue over HTTP: list and inspect jobs, read a job's log, cancel a job."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import PlainTextResponse

from server.catalog import jobs as J
from server.routes import JobId, services_of

router = APIRouter(prefix="/api/jobs", tags=["jobs"])


def _job_or_404(request: Request, job_id: int) -> dict[str, Any]:
    job = J.get_job(services_of(request).catalog, job_id)
    if job is None:
        raise HTTPException(404, f"no job {job_id}")
    return job


@router.get("")
def list_jobs(request: Request, status: str | None = None, run_id: str | None = None,
              limit: int = Query(100, ge=1, le=1000)) -> list[dict[str, Any]]:
    return J.list_jobs(services_of(request).catalog, status=status, run_id=run_id, limit=limit)


@router.get("/{job_id}")
def get_job(request: Request, job_id: JobId) -> dict[str, Any]:
    return _job_or_404(request, job_id)


@router.get("/{job_id}/log", response_class=PlainTextResponse)
def job_log(request: Request, job_id: JobId, tail: int = Query(200, ge=1, le=100_000)) -> str:
    job = _job_or_404(request, job_id)
    path = Path(job["log_path"]) if job.get("log_path") else None
    if path is None or not path.exists():
        return ""
    return "\n".join(path.read_text(encoding="utf-8", errors="replace").splitlines()[-tail:])


@router.post("/{job_id}/cancel")
def cancel_job(request: Request, job_id: JobId) -> dict[str, Any]:
    _job_or_404(request, job_id)
    s = services_of(request)
    job = s.jobs.cancel(job_id)
    assert job is not None
    return job
