"""SQL for the job queue: jobs are claimed atomically, one transaction per state change.

Statuses: queued -> running -> done | failed | cancelled (a queued job can go straight to
cancelled). ``cancel_requested`` is how another process (CLI, web) asks the queue to stop a job.
"""

from __future__ import annotations

import json
from typing import Any

from server.catalog.db import Catalog

_NOW = "strftime('%Y-%m-%dT%H:%M:%fZ','now')"
FINISHED = ("done", "failed", "cancelled")


def _row(row: Any) -> dict[str, Any] | None:
    if row is None:
        return None
    d = dict(row)
    d["args"] = json.loads(d["args"]) if d.get("args") else {}
    d["progress"] = json.loads(d["progress"]) if d.get("progress") else None
    d["cancel_requested"] = bool(d["cancel_requested"])
    return d


def enqueue(catalog: Catalog, kind: str, args: dict[str, Any] | None = None, run_id: str | None = None) -> dict[str, Any]:
    cur = catalog.conn.execute("INSERT INTO jobs (kind, args, run_id) VALUES (?, ?, ?)", (kind, json.dumps(args or {}), run_id))
    assert cur.lastrowid is not None
    job = get_job(catalog, cur.lastrowid)
    assert job is not None
    return job


def get_job(catalog: Catalog, job_id: int) -> dict[str, Any] | None:
    return _row(catalog.conn.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone())


def list_jobs(catalog: Catalog, status: str | None = None, run_id: str | None = None, limit: int = 200) -> list[dict[str, Any]]:
    where, params = [], []
    if status:
        where.append("status = ?")
        params.append(status)
    if run_id:
        where.append("run_id = ?")
        params.append(run_id)
    sql = "SELECT * FROM jobs" + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY id DESC LIMIT ?"
    return [r for r in map(_row, catalog.conn.execute(sql, (*params, limit)).fetchall()) if r is not None]


def claim_next(catalog: Catalog) -> dict[str, Any] | None:
    """Mark the oldest queued job running and return it; None when the queue is empty."""
    with catalog.transaction() as tx:
        row = tx.execute("SELECT id FROM jobs WHERE status = 'queued' ORDER BY id LIMIT 1").fetchone()
        if row is None:
            return None
        tx.execute(f"UPDATE jobs SET status = 'running', started_at = {_NOW} WHERE id = ?", (row[0],))
    return get_job(catalog, int(row[0]))


def set_started(catalog: Catalog, job_id: int, pid: int, log_path: str) -> None:
    catalog.conn.execute("UPDATE jobs SET pid = ?, log_path = ? WHERE id = ?", (pid, log_path, job_id))


def set_progress(catalog: Catalog, job_id: int, progress: dict[str, Any]) -> None:
    catalog.conn.execute("UPDATE jobs SET progress = ? WHERE id = ?", (json.dumps(progress), job_id))


def finish(catalog: Catalog, job_id: int, status: str, returncode: int | None = None, error: str | None = None) -> None:
    if status not in FINISHED:
        raise ValueError(f"finish status must be one of {FINISHED}")
    catalog.conn.execute(
        f"UPDATE jobs SET status = ?, returncode = ?, error = ?, finished_at = {_NOW} WHERE id = ?",
        (status, returncode, error, job_id),
    )


def requeue(catalog: Catalog, job_id: int) -> None:
    """Put a running job back at its place in the queue (shutdown, so that training resumes later)."""
    catalog.conn.execute("UPDATE jobs SET status = 'queued', pid = NULL, started_at = NULL WHERE id = ?", (job_id,))


def request_cancel(catalog: Catalog, job_id: int) -> dict[str, Any] | None:
    """Cancel a queued job now, or flag a running one for the queue to stop; return the job."""
    with catalog.transaction() as tx:
        tx.execute(
            f"UPDATE jobs SET status = 'cancelled', cancel_requested = 1, finished_at = {_NOW} WHERE id = ? AND status = 'queued'",
            (job_id,),
        )
        tx.execute("UPDATE jobs SET cancel_requested = 1 WHERE id = ? AND status = 'running'", (job_id,))
    return get_job(catalog, job_id)


def running(catalog: Catalog) -> list[dict[str, Any]]:
    return list_jobs(catalog, status="running")
