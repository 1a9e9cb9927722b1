"""The job queue over HTTP: list and inspect jobs, read a job's log, cancel a job."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import PlainTextResponse

from server.catalog import jobs as J
from server.catalog.jobs import JobRow, JobStatus
from server.routes import JobId, ServicesDep
from server.services import Services

router = APIRouter(prefix="/api/jobs", tags=["jobs"])


def _job_or_404(s: Services, job_id: int) -> JobRow:
    job = J.get_job(s.catalog, job_id)
    if job is None:
        raise HTTPException(404, f"no job {job_id}")
    return job


@router.get("")
def list_jobs(s: ServicesDep, status: JobStatus | None = None, run_id: str | None = None,
              limit: int = Query(100, ge=1, le=1000)) -> list[JobRow]:
    """Jobs, newest first, optionally of one status or one run."""
    return [j for j in J.list_jobs(s.catalog, status=status, run_id=run_id, limit=limit)]


@router.get("/{job_id}")
def get_job(s: ServicesDep, job_id: JobId) -> JobRow:
    return _job_or_404(s, job_id)


@router.get("/{job_id}/log", response_class=PlainTextResponse)
def job_log(s: ServicesDep, job_id: JobId, tail: int = Query(200, ge=1, le=100_000)) -> str:
    """The last ``tail`` lines of what the job's process printed (progress lines excluded)."""
    job = _job_or_404(s, job_id)
    path = Path(job.log_path) if job.log_path else None
    if path is None or not path.exists():
        return ""
    return "\n".join(path.read_text(encoding="utf-8", errors="replace").splitlines()[-tail:])


@router.post("/{job_id}/cancel")
def cancel_job(s: ServicesDep, job_id: JobId) -> JobRow:
    """Ask the job to stop (SIGTERM, then SIGKILL after a grace period); queued jobs never start."""
    _job_or_404(s, job_id)
    job = s.jobs.cancel(job_id)
    assert job is not None
    return job
