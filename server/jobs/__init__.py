"""A generic job queue: jobs are rows in the catalog, each runs in its own process.

``JobQueue(catalog, paths).start()`` runs queued jobs one at a time (``max_parallel``) in each
lane (:attr:`JobKind.lane`: training and evaluation in ``compute``, dataset builds and exports in
``data``, so minutes of dataset work never wait behind hours of training), as
``python -m <module> <kind> --data-dir D --job-id N --args JSON``; the kinds and their modules
are :data:`server.jobs.kinds.JOB_KINDS`. Jobs may be queued by any
process (web, CLI): the queue polls the catalog and is woken at once by :meth:`submit`.
Cancelling sends SIGTERM (then SIGKILL after a grace period). On :meth:`stop` running jobs are
terminated and put back in the queue so that a training job resumes from its checkpoint at the
next start; on :meth:`start`, jobs left "running" by a crashed server are requeued likewise.

This package must never import torch: the web process imports it.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from server.catalog import Catalog
from server.catalog import jobs as J
from server.catalog.jobs import JobRow
from server.jobs import progress as P
from server.jobs.kinds import JOB_KINDS, JobKind
from server.settings import DataDir

log = logging.getLogger(__name__)


@dataclass
class _Running:
    job: JobRow
    proc: subprocess.Popen[str]
    reader: threading.Thread
    log_path: Path
    term_sent_at: float | None = None
    last_progress: dict[str, Any] | None = field(default=None)


def _alive(pid: int | None) -> bool:
    if not pid:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class JobQueue:
    """Runs catalog jobs in subprocesses; see the module docstring."""

    def __init__(self, catalog: Catalog, paths: DataDir, kinds: dict[str, JobKind] | None = None, max_parallel: int = 1,
                 poll_s: float = 0.5, kill_after_s: float = 30.0, env: dict[str, str] | None = None) -> None:
        self.catalog, self.paths = catalog, paths
        self.kinds = dict(JOB_KINDS if kinds is None else kinds)
        self.max_parallel, self.poll_s, self.kill_after_s = max_parallel, poll_s, kill_after_s
        self.env = env
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._changed = threading.Condition()
        self._running: dict[int, _Running] = {}
        self._thread: threading.Thread | None = None
        self._grace_s: float | None = None
        self.listeners: list[Callable[[dict[str, Any]], None]] = []  # called with (job_id, progress) dicts

    # -- public API -----------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            return
        self._recover()
        self._stopping.clear()
        self._thread = threading.Thread(target=self._loop, name="steerlab-jobs", daemon=True)
        self._thread.start()

    def stop(self, timeout: float | None = None, grace_s: float | None = None) -> None:
        """Terminate running jobs, requeue them, and stop the dispatcher. A job gets
        ``grace_s`` (default ``kill_after_s``) after SIGTERM to save a checkpoint, then SIGKILL;
        either way it is requeued and resumes from its last checkpoint."""
        if grace_s is not None:
            self._grace_s = grace_s
        self._stopping.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout if timeout is not None else self.kill_after_s + 10.0)
            self._thread = None

    def submit(self, kind: str, args: dict[str, Any] | None = None, run_id: str | None = None) -> JobRow:
        if kind not in self.kinds:
            raise ValueError(f"unknown job kind {kind!r}; known: {sorted(self.kinds)}")
        job = J.enqueue(self.catalog, kind, args, run_id)
        self._wake.set()
        return job

    def cancel(self, job_id: int) -> JobRow | None:
        job = J.request_cancel(self.catalog, job_id)
        self._wake.set()
        self._notify()
        return job

    def wait(self, job_id: int, timeout: float) -> JobRow:
        """Block until the job has finished (or raise TimeoutError)."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                job = J.get_job(self.catalog, job_id)
                if job is None:
                    raise KeyError(job_id)
                if job.finished:
                    return job
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"job {job_id} still {job.status} after {timeout} s")
                self._changed.wait(min(left, self.poll_s))

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Block until ``predicate()`` holds, checked whenever a job starts or ends; False on timeout."""
        with self._changed:
            return self._changed.wait_for(predicate, timeout)

    # -- internals ------------------------------------------------------------------------
    def _notify(self) -> None:
        with self._changed:
            self._changed.notify_all()

    def _recover(self) -> None:
        """Jobs left running by a server that is gone: stop any process still alive, then requeue
        each job, except one flagged for cancelling (``steerlab jobs cancel`` while no server ran),
        which ends cancelled and has its kind's failure hook mark its run."""
        for job in J.running(self.catalog):
            if job.pid is not None and _alive(job.pid):
                try:
                    os.killpg(job.pid, signal.SIGTERM)
                except (ProcessLookupError, PermissionError):
                    pass
            if job.cancel_requested:
                J.finish(self.catalog, job.id, "cancelled", P.EXIT_CANCELLED)
                self._on_failure(job, P.EXIT_CANCELLED)
            else:
                J.requeue(self.catalog, job.id)

    def _loop(self) -> None:
        try:
            while not self._stopping.is_set():
                self._reap()
                self._check_cancels()
                for lane, kinds in self._lanes().items():
                    while self._in_lane(lane) < self.max_parallel and not self._stopping.is_set():
                        job = J.claim_next(self.catalog, kinds)
                        if job is None:
                            break
                        self._launch(job)
                # a job of a kind this queue does not know is claimed here and fails at launch
                while not self._stopping.is_set() and (job := J.claim_next(self.catalog, self._unknown_kinds())) is not None:
                    self._launch(job)
                self._wake.wait(self.poll_s)
                self._wake.clear()
        finally:
            self._shutdown()
            self.catalog.close()

    def _lanes(self) -> dict[str, list[str]]:
        """lane -> the kinds that run in it."""
        lanes: dict[str, list[str]] = {}
        for name, kind in self.kinds.items():
            lanes.setdefault(kind.lane, []).append(name)
        return lanes

    def _in_lane(self, lane: str) -> int:
        return sum(1 for e in self._running.values() if (k := self.kinds.get(e.job.kind)) is not None and k.lane == lane)

    def _unknown_kinds(self) -> list[str]:
        """Kinds of queued jobs that this queue has no :class:`JobKind` for (they fail at launch)."""
        rows = self.catalog.conn.execute("SELECT DISTINCT kind FROM jobs WHERE status = 'queued'").fetchall()
        return [r[0] for r in rows if r[0] not in self.kinds]

    def _launch(self, job: JobRow) -> None:
        kind = self.kinds.get(job.kind)
        if kind is None:
            J.finish(self.catalog, job.id, "failed", None, f"unknown job kind {job.kind!r}")
            self._notify()
            return
        log_dir = self.paths.root / "jobs"
        log_dir.mkdir(parents=True, exist_ok=True)
        log_path = log_dir / f"{job.id}.log"
        cmd = [sys.executable, "-u", "-m", kind.module, job.kind, "--data-dir", str(self.paths.root), "--job-id", str(job.id),
               "--args", json.dumps(job.args)]
        env = {**os.environ, **(self.env or {})}
        # The job imports the same steerlab as this process, installed or from a checkout.
        root = str(Path(__file__).resolve().parent.parent.parent)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1, env=env,
                                start_new_session=True)
        J.set_started(self.catalog, job.id, proc.pid, str(log_path))
        entry = _Running(job=job, proc=proc, reader=threading.Thread(), log_path=log_path)
        entry.reader = threading.Thread(target=self._read, args=(entry,), name=f"job-{job.id}-out", daemon=True)
        self._running[job.id] = entry
        entry.reader.start()
        self._notify()

    def _read(self, entry: _Running) -> None:
        last_write = 0.0
        with open(entry.log_path, "a", encoding="utf-8") as log:
            assert entry.proc.stdout is not None
            for line in entry.proc.stdout:
                record = P.parse(line)
                if record is None:
                    log.write(line)
                    log.flush()
                    continue
                entry.last_progress = record
                for cb in list(self.listeners):
                    cb({"job_id": entry.job.id, **record})
                now = time.monotonic()
                if now - last_write > 0.25 or record.get("type") in ("epoch", "end"):
                    J.set_progress(self.catalog, entry.job.id, record)
                    last_write = now
        if entry.last_progress is not None:
            J.set_progress(self.catalog, entry.job.id, entry.last_progress)
        self.catalog.close()
        self._wake.set()

    def _reap(self) -> None:
        for job_id, entry in list(self._running.items()):
            rc = entry.proc.poll()
            if rc is None:
                continue
            entry.reader.join(5.0)
            row = J.get_job(self.catalog, job_id)
            if self._stopping.is_set() and entry.term_sent_at is not None and row is not None and not row.cancel_requested:
                J.requeue(self.catalog, job_id)
            elif rc == P.EXIT_DONE:
                J.finish(self.catalog, job_id, "done", rc)
            elif rc == P.EXIT_CANCELLED or entry.term_sent_at is not None:
                J.finish(self.catalog, job_id, "cancelled", rc)
            else:
                J.finish(self.catalog, job_id, "failed", rc, _tail(entry.log_path))
                self._on_failure(entry.job, rc)
            del self._running[job_id]
            self._notify()

    def _on_failure(self, job: JobRow, rc: int) -> None:
        """Run the kind's failure hook: a process killed outright cannot clean up after itself."""
        kind = self.kinds.get(job.kind)
        try:
            hook = kind.failure_hook() if kind is not None else None
            if hook is not None:
                hook(self.catalog, job, rc)
        except Exception:  # noqa: BLE001 - the queue keeps running whatever a hook does
            log.exception("failure hook of job %s (%s) failed", job.id, job.kind)

    def _terminate(self, entry: _Running) -> None:
        now = time.monotonic()
        try:
            if entry.term_sent_at is None:
                os.killpg(entry.proc.pid, signal.SIGTERM)
                entry.term_sent_at = now
            elif now - entry.term_sent_at > self.kill_after_s:
                os.killpg(entry.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass

    def _check_cancels(self) -> None:
        for job_id, entry in self._running.items():
            job = J.get_job(self.catalog, job_id)
            if job is not None and job.cancel_requested:
                self._terminate(entry)

    def _shutdown(self) -> None:
        deadline = time.monotonic() + (self._grace_s if self._grace_s is not None else self.kill_after_s)
        for entry in self._running.values():
            self._terminate(entry)
        while self._running and time.monotonic() < deadline:
            for entry in list(self._running.values()):
                try:
                    entry.proc.wait(timeout=0.2)
                except subprocess.TimeoutExpired:
                    pass
            self._reap()
        for entry in list(self._running.values()):
            try:
                os.killpg(entry.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            entry.proc.wait(5.0)
        self._reap()


def _tail(path: Path, lines: int = 20) -> str:
    try:
        return "\n".join(path.read_text(encoding="utf-8", errors="replace").splitlines()[-lines:])
    except OSError:
        return ""
