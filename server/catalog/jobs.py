"""SQL for the job queue: jobs are claimed atomically, one transaction per state change.

Statuses: queued -> running -> done | failed | cancelled (a queued job can go straight to
cancelled). ``cancel_requested`` is how another process (CLI, web) asks the queue to stop a job.
Rows come back as :class:`JobRow` with the JSON columns decoded.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any, Literal

from server.catalog.db import Catalog

_NOW = "strftime('%Y-%m-%dT%H:%M:%fZ','now')"
JobStatus = Literal["queued", "running", "done", "failed", "cancelled"]
FINISHED: tuple[JobStatus, ...] = ("done", "failed", "cancelled")


@dataclass(frozen=True)
class JobRow:
    """One row of ``jobs``, fields in column order (the API answers :meth:`to_dict`)."""

    id: int
    kind: str
    args: dict[str, Any]
    """The job's arguments, as the kind's module reads them (``--args JSON``)."""
    status: JobStatus
    run_id: str | None
    created_at: str
    started_at: str | None
    finished_at: str | None
    pid: int | None
    """The process (and its process group) while running."""
    returncode: int | None
    cancel_requested: bool
    progress: dict[str, Any] | None
    """The last progress record the process printed (:mod:`server.jobs.progress`)."""
    error: str | None
    """The tail of the log, when the process failed."""
    log_path: str | None

    @property
    def finished(self) -> bool:
        """Whether the job has ended (done, failed or cancelled)."""
        return self.status in FINISHED

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _row(row: Any) -> JobRow | None:
    if row is None:
        return None
    d = dict(row)
    d["args"] = json.loads(d["args"]) if d["args"] else {}
    d["progress"] = json.loads(d["progress"]) if d["progress"] else None
    d["cancel_requested"] = bool(d["cancel_requested"])
    return JobRow(**d)


def enqueue(catalog: Catalog, kind: str, args: dict[str, Any] | None = None, run_id: str | None = None) -> JobRow:
    cur = catalog.conn.execute("INSERT INTO jobs (kind, args, run_id) VALUES (?, ?, ?)", (kind, json.dumps(args or {}), run_id))
    assert cur.lastrowid is not None
    job = get_job(catalog, cur.lastrowid)
    assert job is not None
    return job


def get_job(catalog: Catalog, job_id: int) -> JobRow | None:
    return _row(catalog.conn.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone())


def list_jobs(catalog: Catalog, status: str | None = None, run_id: str | None = None, limit: int = 200) -> list[JobRow]:
    where, params = [], []
    if status:
        where.append("status = ?")
        params.append(status)
    if run_id:
        where.append("run_id = ?")
        params.append(run_id)
    sql = "SELECT * FROM jobs" + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY id DESC LIMIT ?"
    return [r for r in map(_row, catalog.conn.execute(sql, (*params, limit)).fetchall()) if r is not None]


def claim_next(catalog: Catalog, kinds: Iterable[str] | None = None) -> JobRow | None:
    """Mark the oldest queued job running and return it; None when the queue is empty. With
    ``kinds``, only a job of one of those kinds is claimed (one lane of the queue)."""
    with catalog.transaction() as tx:
        if kinds is None:
            row = tx.execute("SELECT id FROM jobs WHERE status = 'queued' ORDER BY id LIMIT 1").fetchone()
        else:
            names = sorted(set(kinds))
            if not names:
                return None
            marks = ",".join("?" * len(names))
            row = tx.execute(f"SELECT id FROM jobs WHERE status = 'queued' AND kind IN ({marks}) ORDER BY id LIMIT 1",
                             names).fetchone()  # fmt: skip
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


def request_cancel(catalog: Catalog, job_id: int) -> JobRow | None:
    """Cancel a queued job now, or flag a running one for the queue to stop; return the job."""
    with catalog.transaction() as tx:
        tx.execute(
            f"UPDATE jobs SET status = 'cancelled', cancel_requested = 1, finished_at = {_NOW} WHERE id = ? AND status = 'queued'",
            (job_id,),
        )
        tx.execute("UPDATE jobs SET cancel_requested = 1 WHERE id = ? AND status = 'running'", (job_id,))
    return get_job(catalog, job_id)


def requeue_at_back(catalog: Catalog, job_id: int) -> tuple[JobRow, JobRow] | None:
    """Move a queued or running job to the back of the queue: it ends (a queued one cancelled at
    once, a running one flagged for the queue to stop, so a training saves ``last.pt`` and the
    new job resumes it) and a job of the same kind, arguments and run is added. Returns (the old
    row, the new one); None when the job has already ended or does not exist."""
    with catalog.transaction() as tx:
        row = _row(tx.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone())
        if row is None or row.finished:
            return None
        if row.status == "queued":
            tx.execute(f"UPDATE jobs SET status = 'cancelled', cancel_requested = 1, finished_at = {_NOW} WHERE id = ?", (job_id,))
        else:
            tx.execute("UPDATE jobs SET cancel_requested = 1 WHERE id = ?", (job_id,))
        cur = tx.execute("INSERT INTO jobs (kind, args, run_id) VALUES (?, ?, ?)", (row.kind, json.dumps(row.args), row.run_id))
        new_id = cur.lastrowid
    old, new = get_job(catalog, job_id), get_job(catalog, int(new_id or 0))
    assert old is not None and new is not None
    return old, new


def active(catalog: Catalog) -> list[JobRow]:
    """Every queued or running job, oldest first (no limit: what a deletion must not pull data from under)."""
    rows = catalog.conn.execute("SELECT * FROM jobs WHERE status IN ('queued', 'running') ORDER BY id").fetchall()
    return [r for r in map(_row, rows) if r is not None]


def running(catalog: Catalog) -> list[JobRow]:
    return list_jobs(catalog, status="running")
