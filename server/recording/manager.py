"""The recorder the server and the CLI share: one MCAP file and one catalog row per session.

Calls from Zenoh callback threads (:meth:`RecordingManager.on_frameset`, ``on_state``,
``on_command_sent``) only look up the robot's session and enqueue; everything else happens
on the session's writer thread or in the caller of :meth:`start`/:meth:`stop`.
"""

from __future__ import annotations

import logging
import os
import secrets
import threading
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

from robot_agent import software_version
from robot_agent.protocol import Command, Frameset, State, validate_robot_id
from server.catalog import Catalog
from server.catalog import sessions as db
from server.recording import ros2msgs as m
from server.recording.recover import CRASHED_SUFFIX, FileBusy, recover_file
from server.recording.reserve import FULL_DISK, SpaceReserve
from server.recording.session import ActiveSession
from server.recording.summary import scan, write_thumbnail
from server.recording.writer import CHUNK_BYTES, SessionWriter, meta_strings
from server.settings import DataDir

log = logging.getLogger(__name__)

WriterFactory = Callable[[Path, dict[str, str], int], SessionWriter]


class RecordingError(RuntimeError):
    """A start or stop that cannot be done."""


class AlreadyRecording(RecordingError):
    """This robot already has a session being recorded."""


class NotRecording(RecordingError):
    """This robot has no session being recorded."""


def _iso(dt: datetime) -> str:
    return dt.strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


class RecordingManager:
    """Start, feed, stop and recover recordings. Thread-safe.

    ``writer_factory`` builds the per-session :class:`SessionWriter` (tests inject one that
    can be held still); ``sync_interval_s`` is how often the writer closes its chunk, fsyncs
    and writes progress to the catalog.
    """

    def __init__(
        self,
        paths: DataDir,
        catalog: Catalog,
        queue_size: int = 512,
        *,
        sync_interval_s: float = 2.0,
        chunk_bytes: int = CHUNK_BYTES,
        writer_factory: WriterFactory | None = None,
    ) -> None:
        self.paths = paths.ensure()
        self.catalog = catalog
        self.queue_size = queue_size
        self.sync_interval_s = sync_interval_s
        self.chunk_bytes = chunk_bytes
        self.writer_factory: WriterFactory = writer_factory or SessionWriter
        self._lock = threading.Lock()
        self._active: dict[str, ActiveSession] = {}
        self.reserve = SpaceReserve(self.paths.recordings)
        self.reserve.ensure()

    # -- lifecycle ----------------------------------------------------------------------------

    def _new_id(self, robot_id: str, now: datetime) -> str:
        while True:
            sid = f"{now:%Y%m%d-%H%M%S}-{robot_id}-{secrets.token_hex(2)}"
            if db.get(self.catalog, sid) is None and not (self.paths.recordings / f"{sid}.mcap").exists():
                return sid

    def start(self, robot_id: str, metadata: dict[str, Any] | None = None) -> str:
        """Open a new session for ``robot_id``; return its id. Raises :class:`AlreadyRecording`."""
        validate_robot_id(robot_id)
        meta = dict(metadata or {})
        with self._lock:
            if robot_id in self._active:
                raise AlreadyRecording(f"robot {robot_id!r} is already recording {self._active[robot_id].session_id}")
            self.reserve.ensure()  # made again after a full disk used it, if there is room now
            now = datetime.now(timezone.utc)
            sid = self._new_id(robot_id, now)
            meta.setdefault("software_version", software_version())
            record = {"session_id": sid, "robot_id": robot_id, "world": "", "seed": "", "operator": "", **meta}
            record["started_at"] = _iso(now)
            path = self.paths.recordings / f"{sid}.mcap"
            writer = self.writer_factory(path, meta_strings(record), self.chunk_bytes)
            try:
                self._insert(sid, robot_id, now, path, meta)
            except Exception:
                writer.abort()
                path.unlink(missing_ok=True)
                raise
            session = ActiveSession(sid, robot_id, writer, self.queue_size, self.sync_interval_s, self._progress)
            session.start()
            self._active[robot_id] = session
        log.info("recording %s to %s", sid, path)
        return sid

    def _insert(self, sid: str, robot_id: str, now: datetime, path: Path, meta: dict[str, Any]) -> None:
        """The catalog row of a new session, status ``recording``."""
        seed = meta.get("seed")
        db.insert(
            self.catalog,
            db.SessionRow(
                id=sid, robot_id=robot_id, started_at=_iso(now), path=self._rel(path), status="recording",
                operator=meta.get("operator"), world=meta.get("world"),
                seed=int(seed) if isinstance(seed, (int, str)) and str(seed).lstrip("-").isdigit() else None,
                metadata=meta,
            ),
        )  # fmt: skip

    def stop(self, robot_id: str) -> dict[str, Any]:
        """Finish the robot's session: drain, close the file, update the catalog; return its row."""
        with self._lock:
            session = self._active.pop(robot_id, None)
        if session is None:
            raise NotRecording(f"robot {robot_id!r} is not recording")
        return self._finish(session)

    def close(self) -> None:
        """Stop every session (the SIGTERM/SIGINT path). Never raises for one bad session."""
        with self._lock:
            active, self._active = list(self._active.values()), {}
        for session in active:
            try:
                self._finish(session)
            except Exception:
                log.exception("could not finish session %s", session.session_id)

    def _finish(self, session: ActiveSession) -> dict[str, Any]:
        session.finish()
        w, c = session.writer, session.counters
        sid, path = session.session_id, w.path
        if session.thread.is_alive():
            # The writer is stuck: leave the row "recording" so a later start recovers the file.
            db.update(self.catalog, sid, error=session.error)
            raise RecordingError(f"session {sid}: {session.error}")
        fields: dict[str, Any] = {}
        if session.error is None:
            try:
                w.close(summary=self._counts(session))
            except Exception as exc:
                log.exception("closing %s failed", sid)
                session.error = f"{type(exc).__name__}: {exc}"
        if session.error is not None:
            w.abort()
            fields["error"] = session.error
            row = db.get(self.catalog, sid)
            try:  # a writer that failed mid-chunk leaves the same kind of file as a crash
                assert row is not None
                row.frames = max(row.frames, w.frames)  # what was written, for lost_crash
                self._recover_row(row)
            except Exception as exc:
                log.exception("recovering failed session %s", sid)
                fields.update(status="failed", error=f"{session.error}; recovery: {exc}")
            fields.update(lost_gap=c.lost_gap, lost_overflow=c.lost_overflow, lost_bad=c.lost_bad, dropped_other=c.dropped_other)
            db.update(self.catalog, sid, ended_at=db.utc_now_iso(), **fields)
            return self._row_dict(sid)
        thumb = self.paths.recordings / f"{sid}.thumb.jpg"
        has_thumb = write_thumbnail(path, thumb, w.first_capture_ns, w.last_capture_ns)
        counts = {**self._counts(session), "bytes": path.stat().st_size}
        db.update(
            self.catalog, sid, status="complete", ended_at=db.utc_now_iso(),
            thumbnail=self._rel(thumb) if has_thumb else None, **counts,
        )  # fmt: skip
        log.info("session %s complete: %d frames", sid, w.frames)
        return self._row_dict(sid)

    # -- producers (Zenoh callback threads) ------------------------------------------------

    def on_frameset(self, robot_id: str, fs: Frameset, received_ns: int) -> None:
        """Queue a frameset for the robot's session, if it has one. Never blocks."""
        session = self._active.get(robot_id)
        if session is not None:
            session.offer_frameset(fs, received_ns)

    def wait_for_room(self, robot_id: str, timeout_s: float = 10.0, margin: int = 8) -> bool:
        """Block until the robot's session queue has room for ``margin`` more items.

        Only for producers that may wait (offline collection, whose agent blocks on Zenoh's
        congestion control in turn), so that a faster-than-real-time recording never
        overflows; live robots never call it. False if still full after ``timeout_s``.
        """
        session = self._active.get(robot_id)
        if session is None:
            return True
        q = session.queue
        with q.not_full:
            return q.not_full.wait_for(lambda: q.maxsize - len(q.queue) >= margin, timeout_s)  # under q.mutex

    def on_command_sent(self, robot_id: str, cmd: Command) -> None:
        session = self._active.get(robot_id)
        if session is not None:
            session.offer("cmd", cmd)

    def on_state(self, robot_id: str, st: State) -> None:
        session = self._active.get(robot_id)
        if session is not None:
            session.offer("state", st)

    def mark(self, robot_id: str, event: dict[str, Any], stamp_ns: int | None = None) -> bool:
        """Add an event (``robot_lost``, ``robot_back``, ``takeover``...) to the robot's session,
        stamped now or at ``stamp_ns`` (the robot's clock, e.g. sim time faster than real
        time); False when it is not recording."""
        session = self._active.get(robot_id)
        if session is None:
            return False
        with session.lock:
            session.counters.events.append((dict(event), time.time_ns() if stamp_ns is None else int(stamp_ns)))
        return True

    # -- queries ------------------------------------------------------------------------------

    def status(self, robot_id: str) -> dict[str, Any] | None:
        """Live counts of the robot's session, or None when it is not recording."""
        session = self._active.get(robot_id)
        return session.status() if session is not None else None

    def recording(self) -> dict[str, str]:
        """robot id -> session id of every session being recorded."""
        return {rid: s.session_id for rid, s in list(self._active.items())}

    # -- recovery -----------------------------------------------------------------------------

    def recover_unfinished(self) -> list[str]:
        """Recover every session left ``recording`` by a crash; return the ids recovered.

        Sessions whose file is locked by a live writer (here or in another process) are left
        alone; a session whose file is gone is marked ``failed``.
        """
        live = {s.session_id for s in list(self._active.values())}
        done = []
        for row in db.unfinished(self.catalog):
            if row.id in live:
                continue
            try:
                if self._recover_row(row) == "recovered":
                    done.append(row.id)
            except FileBusy:
                log.info("session %s is live in another process; not recovering", row.id)
            except Exception as exc:
                log.exception("cannot recover session %s", row.id)
                db.update(self.catalog, row.id, status="failed", error=f"recovery failed: {exc}")
        return done

    def _recover_row(self, row: db.SessionRow) -> str:
        path = self.paths.root / row.path
        if not path.exists():
            db.update(self.catalog, row.id, status="failed", error="recording file missing")
            return "failed"
        mtime = datetime.fromtimestamp(path.stat().st_mtime, timezone.utc)
        try:
            rec = recover_file(path)
        except OSError as exc:
            # The disk is so full that even the footer does not fit: use the reserve.
            if exc.errno not in FULL_DISK or not self.reserve.release():
                raise
            rec = recover_file(path)
        facts = scan(path)
        crashed = rec.crashed_path
        if crashed is None and m.METADATA_RECOVERY in facts.metadata:
            # Recovered before, but the process died before the catalog heard of it.
            candidate = path.with_name(path.name + CRASHED_SUFFIX)
            crashed = candidate if candidate.exists() else path
        status = "recovered" if crashed is not None else "complete"
        thumb = self.paths.recordings / f"{row.id}.thumb.jpg"
        has_thumb = write_thumbnail(path, thumb, facts.first_capture_ns, facts.last_capture_ns)
        db.update(
            self.catalog, row.id, status=status, recovered=crashed is not None, ended_at=_iso(mtime),
            frames=facts.frames, bytes=path.stat().st_size, duration_s=facts.duration_s,
            first_capture_ns=facts.first_capture_ns, last_capture_ns=facts.last_capture_ns,
            lost_gap=max(facts.lost_gap, row.lost_gap), lost_overflow=max(facts.lost_overflow, row.lost_overflow),
            lost_bad=max(facts.lost_bad, row.lost_bad),
            lost_crash=max(0, row.frames - facts.frames), label_histogram=facts.histogram,
            crashed_path=self._rel(crashed) if crashed is not None and crashed != path else None,
            thumbnail=self._rel(thumb) if has_thumb else None,
        )  # fmt: skip
        log.warning("session %s %s: %d frames kept (%s)", row.id, status, facts.frames, rec.stop_reason)
        return status

    # -- helpers ------------------------------------------------------------------------------

    def _rel(self, path: Path) -> str:
        return os.path.relpath(path, self.paths.root)

    def _counts(self, session: ActiveSession) -> dict[str, Any]:
        w, c = session.writer, session.counters
        duration = w.duration_s
        return {
            "frames": w.frames, "bytes": w.bytes, "lost_gap": c.lost_gap, "lost_overflow": c.lost_overflow,
            "lost_bad": c.lost_bad, "dropped_other": c.dropped_other, "duration_s": duration, "first_capture_ns": w.first_capture_ns,
            "last_capture_ns": w.last_capture_ns, "label_histogram": dict(w.histogram),
        }  # fmt: skip

    def _progress(self, session: ActiveSession) -> None:
        """Writer thread, every sync: counts to the catalog, so that a crash leaves recent ones."""
        try:
            db.update(self.catalog, session.session_id, **self._counts(session))
        except Exception:
            log.exception("progress update of %s failed", session.session_id)

    def _row_dict(self, sid: str) -> dict[str, Any]:
        row = db.get(self.catalog, sid)
        assert row is not None
        return row.to_dict()
