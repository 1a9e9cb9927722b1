"""The curation service: sessions with their recordings, indexes, edits, trash and timelines.

One :class:`Library` per process (the web app keeps one on ``app.state``; the CLI makes one).
It resolves a session id (or a unique prefix of one) to its catalog row and recording, keeps
the frame indexes and a few open readers, and turns edits into effective frames. Errors are
typed so that the API can answer 404/409/422 and the CLI can print one clear line.
"""

from __future__ import annotations

import os
import shutil
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from server.catalog import edits as E
from server.catalog import sessions as S
from server.catalog.db import Catalog
from server.curate import edit_rules as ed
from server.curate import labels as lab
from server.curate.frames import FrameIndex, FrameReader, load_index
from server.durable import fsync_dir
from server.settings import DataDir


class SessionNotFound(LookupError):
    """No session (or no unique one) matches the id given."""


class SessionStateError(RuntimeError):
    """The session cannot do that now (still recording, already in the trash, ...)."""


class Library:
    """Sessions as curation sees them. Thread-safe."""

    def __init__(self, paths: DataDir, catalog: Catalog, open_readers: int = 4) -> None:
        self.paths = paths
        self.catalog = catalog
        self.cache_dir = paths.root / "cache"
        self._lock = threading.Lock()
        self._indexes: OrderedDict[str, tuple[str, FrameIndex]] = OrderedDict()
        self._readers: OrderedDict[str, FrameReader] = OrderedDict()
        self._open_readers = open_readers

    # -- sessions ---------------------------------------------------------------------------

    def session(self, sid: str) -> S.SessionRow:
        """The session with id ``sid``, or the only one whose id starts with it."""
        row = S.get(self.catalog, sid)
        if row is not None:
            return row
        found = S.find(self.catalog, sid) if sid else []
        if len(found) == 1:
            return found[0]
        if not found:
            raise SessionNotFound(f"no session {sid!r}")
        raise SessionNotFound(f"{sid!r} matches {len(found)} sessions: {', '.join(r.id for r in found[:5])}...")

    def recording_path(self, row: S.SessionRow) -> Path:
        return self.paths.root / row.path

    def index(self, row: S.SessionRow) -> FrameIndex:
        """The frame index of a session's recording (memory, then disk cache, then a scan)."""
        path = self.recording_path(row)
        try:
            st = path.stat()
            stamp = f"{path}:{st.st_size}:{st.st_mtime_ns}"
        except FileNotFoundError:
            stamp = ""
        with self._lock:
            hit = self._indexes.get(row.id)
            if hit is not None and hit[0] == stamp:
                self._indexes.move_to_end(row.id)
                return hit[1]
        idx = load_index(path, self.cache_dir)
        with self._lock:
            self._indexes[row.id] = (stamp, idx)
            while len(self._indexes) > 32:
                self._indexes.popitem(last=False)
        return idx

    def reader(self, row: S.SessionRow) -> FrameReader:
        """An open reader of the session's recording (kept for the next frame request)."""
        idx = self.index(row)
        with self._lock:
            r = self._readers.get(row.id)
            if r is not None and r.index is idx and r.path == self.recording_path(row):
                self._readers.move_to_end(row.id)
                return r
        r = FrameReader(self.recording_path(row), idx)
        with self._lock:
            old = self._readers.pop(row.id, None)
            self._readers[row.id] = r
            evicted = []
            while len(self._readers) > self._open_readers:
                evicted.append(self._readers.popitem(last=False)[1])
        for x in ([old] if old is not None and old is not r else []) + evicted:
            x.close()
        return r

    def _drop(self, sid: str) -> None:
        with self._lock:
            r = self._readers.pop(sid, None)
            self._indexes.pop(sid, None)
        if r is not None:
            r.close()

    def close(self) -> None:
        with self._lock:
            readers, self._readers = list(self._readers.values()), OrderedDict()
        for r in readers:
            r.close()

    # -- edits ------------------------------------------------------------------------------

    def effective(self, row: S.SessionRow, edits: list[ed.Edit] | None = None) -> tuple[FrameIndex, ed.Effective]:
        """The session's frame index and its effective frames under ``edits`` (default: its active edits)."""
        idx = self.index(row)
        active = E.active_edits(self.catalog, row.id) if edits is None else edits
        return idx, ed.apply(idx.n, active, idx.angular)

    def add_edit(self, sid: str, edit: ed.Edit) -> E.EditRow:
        row = self.session(sid)
        if row.status == "recording":
            raise SessionStateError(f"session {row.id} is still recording; edit it once it is stopped")
        if row.deleted_at:
            raise SessionStateError(f"session {row.id} is in the trash; restore it first")
        return E.add(self.catalog, row.id, edit, self.index(row).n)

    def undo(self, sid: str) -> E.EditRow | None:
        return E.undo(self.catalog, self.session(sid).id)

    def redo(self, sid: str) -> E.EditRow | None:
        return E.redo(self.catalog, self.session(sid).id)

    def edits_view(self, row: S.SessionRow) -> dict[str, Any]:
        """Every active edit with what it removes or changes, and the undo/redo state."""
        _, eff = self.effective(row)
        return {**eff.summary(), **E.history(self.catalog, row.id),
                "redo_stack": [r.to_dict() for r in E.list_edits(self.catalog, row.id, True) if r.state == "undone"]}

    def label_shift(self, row: S.SessionRow, shift_ms: float) -> dict[str, Any]:
        idx, eff = self.effective(row)
        return lab.shift_effect(idx.capture_ns, eff.labels, eff.keep, shift_ms)

    # -- trash ------------------------------------------------------------------------------

    def _move(self, rel: str | None, dest_dir: Path) -> str | None:
        if not rel:
            return rel
        src = self.paths.root / rel
        if not src.exists():
            return rel
        dest = dest_dir / src.name
        if dest.exists():
            raise SessionStateError(f"cannot move {src.name}: {dest} already exists")
        dest_dir.mkdir(parents=True, exist_ok=True)
        os.replace(src, dest) if src.stat().st_dev == dest_dir.stat().st_dev else shutil.move(src, dest)
        return os.path.relpath(dest, self.paths.root)

    def trash(self, sid: str) -> S.SessionRow:
        """Move a session's files to ``<data>/trash/`` and mark it deleted (restorable)."""
        row = self.session(sid)
        if row.deleted_at:
            raise SessionStateError(f"session {row.id} is already in the trash")
        if row.status == "recording":
            raise SessionStateError(f"session {row.id} is still recording; stop it first")
        self._drop(row.id)
        moved = {k: self._move(getattr(row, k), self.paths.trash) for k in ("path", "thumbnail", "crashed_path")}
        S.update(self.catalog, row.id, deleted_at=S.utc_now_iso(), **moved)
        return self.session(row.id)

    def restore(self, sid: str) -> S.SessionRow:
        """Bring a session back from the trash."""
        row = self.session(sid)
        if not row.deleted_at:
            raise SessionStateError(f"session {row.id} is not in the trash")
        self._drop(row.id)
        moved = {k: self._move(getattr(row, k), self.paths.recordings) for k in ("path", "thumbnail", "crashed_path")}
        S.update(self.catalog, row.id, deleted_at=None, **moved)
        return self.session(row.id)

    def purge(self, sid: str) -> int:
        """Delete a session in the trash for good: its files there, its cached frame index and its
        catalog row (with its edits); return the bytes freed. Only the trash is purged, so a
        session is always trashed (and restorable) first. The files go before the row, so a purge
        cut short leaves the session listed in the trash with "file missing", and purging it again
        finishes. Datasets built from it keep their frames, which are copies."""
        row = self.session(sid)
        if row.id != sid:
            raise SessionNotFound(f"no session {sid!r}: a purge needs the whole id ({row.id}?), as it cannot be undone")
        if not row.deleted_at:
            raise SessionStateError(f"session {row.id} is not in the trash; `steerlab sessions delete {row.id}` moves it there first")
        self._drop(row.id)
        trash = self.paths.trash.resolve()
        files = [self.paths.root / rel for rel in (row.path, row.thumbnail, row.crashed_path) if rel]
        outside = [f for f in files if f.resolve().parent != trash]
        if outside:
            raise SessionStateError(f"session {row.id}'s file {outside[0]} is not in {trash}; not purging it")
        if row.path:
            files.append(self.cache_dir / f"{Path(row.path).stem}.frames.npz")
        freed = 0
        for f in files:
            try:
                size = f.stat().st_size
                f.unlink()
            except FileNotFoundError:
                continue
            except OSError as exc:  # the row stays, so purging again finishes once the file can go
                raise SessionStateError(f"session {row.id}: could not remove {f}: {exc.strerror or exc}") from None
            freed += size
        if trash.is_dir():
            fsync_dir(trash)
        S.delete(self.catalog, row.id)
        return freed

    # -- views ------------------------------------------------------------------------------

    def list_view(self, q: str = "", sort: str = "started_at", desc: bool = True, deleted: bool = False) -> list[dict[str, Any]]:
        """Sessions for the list page: search over id/robot/world/operator/notes and the closed-loop
        tags (suite, driver, DAgger chain), sorted."""
        rows = S.list_sessions(self.catalog, include_deleted=True)
        rows = [r for r in rows if bool(r.deleted_at) == deleted]
        words = [w for w in q.lower().split() if w]
        counts = E.counts_by_session(self.catalog)
        out = []
        for r in rows:
            tags = [r.metadata.get(k, "") for k in ("notes", "suite", "driver", "dagger")]
            hay = " ".join(str(x) for x in (r.id, r.robot_id, r.world, r.operator, r.status, *tags,
                                             "recovered" if r.recovered else "")).lower()
            if all(w in hay for w in words):
                d = r.to_dict()
                d["edits"] = counts.get(r.id, 0)
                d["file_exists"] = self.recording_path(r).exists()
                out.append(d)
        keys = {"started_at", "duration_s", "frames", "bytes", "robot_id", "world", "id", "lost"}
        if sort not in keys:
            raise ValueError(f"cannot sort by {sort!r}; use one of {sorted(keys)}")
        numeric = sort in ("duration_s", "frames", "bytes", "lost")
        out.sort(key=lambda d: (d.get(sort) is not None, (d.get(sort) or 0) if numeric else str(d.get(sort) or "")),
                 reverse=desc)
        return out

    def timeline(self, row: S.SessionRow) -> dict[str, Any]:
        """What the viewer draws: per-frame times and labels, sent commands, markers, edits."""
        idx, eff = self.effective(row)
        t0 = int(idx.capture_ns[0])

        def rel(ns: Any) -> Any:
            return np.round((np.asarray(ns, np.int64) - t0) / 1e9, 4).tolist()

        def frame_of(ns: int) -> int:
            return int(np.clip(np.searchsorted(idx.capture_ns, ns), 0, idx.n - 1))

        markers: list[dict[str, Any]] = []
        prev_col, prev_stop = 0, None
        for k, ns in enumerate(idx.state_ns.tolist()):
            col, stop = int(idx.state_collisions[k]), idx.state_stop[k]
            if col > prev_col or (bool(idx.state_in_collision[k]) and k and not bool(idx.state_in_collision[k - 1])):
                markers.append({"type": "collision", "t_ns": ns, "detail": f"collisions {col}"})
            if stop == "cmd_timeout" and prev_stop != "cmd_timeout":
                markers.append({"type": "watchdog", "t_ns": ns, "detail": "watchdog stop (no command in time)"})
            prev_col, prev_stop = max(prev_col, col), stop
        for ev in idx.events:
            if ev.get("type") in ("gap", "overflow", "recovered", "seq_reset", "takeover", "handback"):
                detail = {k: v for k, v in ev.items() if k not in ("t_ns", "type")}
                markers.append({"type": ev["type"], "t_ns": ev["t_ns"], "detail": detail})
        for m in markers:
            m["frame"] = frame_of(m["t_ns"])
            m["t_s"] = round((m.pop("t_ns") - t0) / 1e9, 4)
        return {
            "session_id": row.id,
            "n": idx.n,
            "t0_ns": t0,
            "duration_s": round((int(idx.capture_ns[-1]) - t0) / 1e9, 4),
            "width": idx.width,
            "height": idx.height,
            "t_s": rel(idx.capture_ns),
            "seq": idx.seq.tolist(),
            "applied": np.round(idx.angular, 4).tolist(),
            "label": np.round(eff.labels, 4).tolist(),
            "keep": eff.keep.astype(np.int8).tolist(),
            "sent": {"t_s": rel(idx.sent_ns), "angular": np.round(idx.sent_angular, 4).tolist()},
            "markers": markers,
            "truncated": idx.truncated,
            "incomplete_frames": idx.incomplete_frames,
            **self.edits_view(row),
        }
