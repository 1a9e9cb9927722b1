"""``/api/sessions``: list, view, edit, export, import, trash, restore and purge recorded sessions.

Frames are served straight from the MCAP by index (``/frames/{i}/color.jpg`` is the JPEG as
recorded; ``/frames/{i}/depth.jpg`` a false-color view, ``depth.png`` the raw 16-bit mm).
Edits are non-destructive rows in the catalog with undo/redo; invalid or overlapping edits
answer 422 with the reason.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import FileResponse, Response
from pydantic import BaseModel, Field

from server.catalog.edits import EditRow
from server.routes import http_errors, library, services_of
from server.routes.body import Body
from server.routes.models import Open, SessionView

router = APIRouter(prefix="/api/sessions", tags=["sessions"])
_IMMUTABLE = {"Cache-Control": "public, max-age=86400, immutable"}


class SessionListItem(SessionView):
    edits: int
    """Active edits."""
    file_exists: bool


class ImportFile(BaseModel):
    name: str
    """Relative to the ``imports/`` folder."""
    bytes: int
    modified: float
    kind: Literal["file", "rosbag2"]


class ImportsFolder(BaseModel):
    folder: str
    files: list[ImportFile]


class EditsView(BaseModel):
    """The effective frames after the active edits, each edit's effect, and undo/redo."""

    recorded: int
    effective: int
    removed: int
    relabeled: int
    trim: list[int] | None
    """The kept range ``[start, end)`` of the trim, if any."""
    edits: list[dict[str, Any]]
    """Each active edit with the frames it removes or changes."""
    can_undo: int
    can_redo: int
    redo_stack: list[EditRow]


class SessionDetail(SessionView, Open):
    """The catalog row; with the recording readable, also every field of :class:`EditsView`."""

    file_exists: bool


class Timeline(Open):
    """Per-frame arrays (times, labels, keep flags), sent commands, markers, and the edits view."""

    session_id: str
    n: int
    t0_ns: int
    duration_s: float
    t_s: list[float]
    applied: list[float]
    label: list[float]
    keep: list[int]
    markers: list[dict[str, Any]]


class LabelShift(BaseModel):
    """The label histogram of the kept frames before and after a latency shift."""

    shift_ms: float
    before: dict[str, int]
    after: dict[str, int]
    frames_before: int
    frames_after: int
    dropped: int
    changed: int


class EditAdded(EditsView):
    added: EditRow


class EditUndone(EditsView):
    undone: EditRow | None


class EditRedone(EditsView):
    redone: EditRow | None


class SessionExported(BaseModel):
    path: str
    frames: int
    messages: int
    bytes: int
    url: str
    """Where to download it."""


class Imported(BaseModel):
    session_id: str
    frames: int
    source: str
    kind: str
    topics: dict[str, str | None]
    """Role (color, depth, cmd, camera_info) -> the topic imported."""
    skipped: dict[str, int]


@router.get("", response_model=list[SessionListItem])
def list_sessions(request: Request, q: str = "", sort: str = "started_at", desc: bool = True,
                  deleted: bool = False) -> list[dict[str, Any]]:  # fmt: skip
    """Sessions (or the trash, ``deleted=true``), searched by words in id/robot/world/operator/notes."""
    return http_errors(lambda: library(request).list_view(q, sort, desc, deleted))


@router.get("/imports", response_model=ImportsFolder)
def list_imports(request: Request) -> dict[str, Any]:
    """What waits in the ``imports/`` folder: files, and rosbag2 folders (a directory with a
    ``metadata.yaml``) as one entry each, ``kind: "rosbag2"``; names are relative to it."""
    from server.curate.rosbag2 import is_bag_dir

    root = library(request).paths.imports.resolve()
    entries: list[Path] = sorted(p for p in root.rglob("*") if root in p.resolve().parents)
    bags = [p for p in entries if is_bag_dir(p)]
    files = []
    for p in entries:
        if p.name.startswith(".") or any(b in p.parents for b in bags):
            continue
        if p in bags:
            size = sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
            files.append({"name": p.relative_to(root).as_posix(), "bytes": size, "modified": p.stat().st_mtime,
                          "kind": "rosbag2"})  # fmt: skip
        elif p.is_file():
            st = p.stat()
            files.append({"name": p.relative_to(root).as_posix(), "bytes": st.st_size, "modified": st.st_mtime,
                          "kind": "file"})  # fmt: skip
    return {"folder": str(root), "files": files}


class ImportInFlight(BaseModel):
    path: str
    """The source's name under ``imports/``."""
    phase: str
    """``starting``, ``reading`` (messages decoded) or ``writing`` (frames written)."""
    done: int
    total: int
    """0 while unknown (a bag without summary statistics)."""
    started: float


@router.get("/imports/progress", response_model=list[ImportInFlight])
def import_progress(request: Request) -> list[dict[str, Any]]:
    """The imports running now, each with its phase and counts (the Sessions page polls this
    while its import request is waiting)."""
    return services_of(request).imports.snapshot()


@router.get("/{sid}", response_model=SessionDetail)
def get_session(sid: str, request: Request) -> dict[str, Any]:
    """The catalog row, plus the effective frames and edits when the recording is readable."""
    lib = library(request)

    def go() -> dict[str, Any]:
        row = lib.session(sid)
        out: dict[str, Any] = row.to_dict()
        out["file_exists"] = lib.recording_path(row).exists()
        if out["file_exists"]:
            out.update(lib.edits_view(row))
        return out

    return http_errors(go)


@router.get("/{sid}/timeline", response_model=Timeline)
def timeline(sid: str, request: Request) -> dict[str, Any]:
    """Per-frame times, labels and keep flags; sent commands; collision/watchdog/gap markers; edits."""
    lib = library(request)
    return http_errors(lambda: lib.timeline(lib.session(sid)))


@router.get("/{sid}/frames/{i}/color.jpg")
def color_frame(sid: str, i: int, request: Request) -> Response:
    lib = library(request)
    data = http_errors(lambda: lib.reader(lib.session(sid)).color_jpeg(i))
    return Response(data, media_type="image/jpeg", headers=_IMMUTABLE)


@router.get("/{sid}/frames/{i}/depth.jpg")
def depth_view(sid: str, i: int, request: Request, max_mm: int = Query(5000, ge=100, le=65535)) -> Response:
    """Depth as a false-color JPEG for display (invalid pixels black)."""
    import cv2

    from robot_agent.codec import colorize_depth

    lib = library(request)
    depth = http_errors(lambda: lib.reader(lib.session(sid)).depth_mm(i))
    rgb = colorize_depth(depth, max_mm=max_mm)
    _ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
    return Response(buf.tobytes(), media_type="image/jpeg", headers=_IMMUTABLE)


@router.get("/{sid}/frames/{i}/depth.png")
def depth_raw(sid: str, i: int, request: Request) -> Response:
    """Depth exactly as recorded, as a 16-bit PNG of millimetres."""
    from robot_agent.codec import encode_depth

    lib = library(request)
    depth = http_errors(lambda: lib.reader(lib.session(sid)).depth_mm(i))
    return Response(encode_depth(depth.copy()), media_type="image/png", headers=_IMMUTABLE)


@router.get("/{sid}/thumbnail.jpg")
def thumbnail(sid: str, request: Request) -> Response:
    """The recorder's thumbnail, or the middle frame's color when there is none."""
    lib = library(request)

    def go() -> Response:
        row = lib.session(sid)
        if row.thumbnail and (lib.paths.root / row.thumbnail).exists():
            return FileResponse(lib.paths.root / row.thumbnail, media_type="image/jpeg")
        r = lib.reader(row)
        return Response(r.color_jpeg(r.index.n // 2), media_type="image/jpeg")

    return http_errors(go)


class EditBody(Body):
    """A new edit: frames ``[start, end)`` by index in the recording."""

    kind: str = Field(description="trim | exclude | relabel")
    start: int
    end: int
    angular: float | None = Field(default=None, description="relabel: the steering level, rad/s")
    note: str = Field(default="", max_length=500)


@router.get("/{sid}/edits", response_model=EditsView)
def get_edits(sid: str, request: Request) -> dict[str, Any]:
    """Active edits with the frames each removes or changes, and what can be undone/redone."""
    lib = library(request)
    return http_errors(lambda: lib.edits_view(lib.session(sid)))


@router.post("/{sid}/edits", response_model=EditAdded)
def add_edit(sid: str, body: EditBody, request: Request) -> dict[str, Any]:
    """Add an edit; 422 with the reason if its range is invalid or it overlaps another."""
    from server.curate.edit_rules import Edit

    lib = library(request)

    def go() -> dict[str, Any]:
        row = lib.add_edit(sid, Edit(body.kind, body.start, body.end, body.angular, None, body.note))
        return {"added": row.to_dict(), **lib.edits_view(lib.session(sid))}

    return http_errors(go)


@router.post("/{sid}/edits/undo", response_model=EditUndone)
def undo(sid: str, request: Request) -> dict[str, Any]:
    lib = library(request)

    def go() -> dict[str, Any]:
        row = lib.undo(sid)
        return {"undone": row.to_dict() if row else None, **lib.edits_view(lib.session(sid))}

    return http_errors(go)


@router.post("/{sid}/edits/redo", response_model=EditRedone)
def redo(sid: str, request: Request) -> dict[str, Any]:
    lib = library(request)

    def go() -> dict[str, Any]:
        row = lib.redo(sid)
        return {"redone": row.to_dict() if row else None, **lib.edits_view(lib.session(sid))}

    return http_errors(go)


@router.get("/{sid}/labels", response_model=LabelShift)
def labels(sid: str, request: Request, shift_ms: float = 0.0) -> dict[str, Any]:
    """The label histogram of the effective frames before and after a latency shift."""
    lib = library(request)
    return http_errors(lambda: lib.label_shift(lib.session(sid), shift_ms))


class ExportBody(Body):
    overwrite: bool = True


def _export(lib: Any, sid: str, overwrite: bool, version: str) -> dict[str, Any]:
    from server.catalog import edits as E
    from server.curate.session_export import export_session

    row = lib.session(sid)
    idx, eff = lib.effective(row)
    dest = lib.paths.exports / f"{row.id}.edited.mcap"
    res = export_session(lib.recording_path(row), idx, eff, E.active_edits(lib.catalog, row.id), dest, row.id,
                         version, overwrite=overwrite)  # fmt: skip
    return {**res.to_dict(), "url": f"/api/sessions/{row.id}/export.mcap"}


@router.post("/{sid}/export", response_model=SessionExported)
async def export(sid: str, request: Request, body: ExportBody | None = None) -> dict[str, Any]:
    """Write ``<data>/exports/<id>.edited.mcap`` with the edits applied (the original is untouched)."""
    lib = library(request)
    overwrite = True if body is None else body.overwrite
    return await asyncio.to_thread(http_errors, lambda: _export(lib, sid, overwrite, request.app.version))


@router.get("/{sid}/export.mcap")
def download_export(sid: str, request: Request) -> FileResponse:
    """The last export of the session (POST /export first)."""
    lib = library(request)
    row = http_errors(lambda: lib.session(sid))
    path = lib.paths.exports / f"{row.id}.edited.mcap"
    if not path.exists():
        raise HTTPException(404, f"session {row.id} has not been exported; POST /api/sessions/{row.id}/export first")
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)


@router.delete("/{sid}", response_model=SessionView)
def delete(sid: str, request: Request) -> dict[str, Any]:
    """Move the session to the trash (``<data>/trash/``); restorable."""
    lib = library(request)
    return http_errors(lambda: lib.trash(sid).to_dict())


@router.post("/{sid}/restore", response_model=SessionView)
def restore(sid: str, request: Request) -> dict[str, Any]:
    """Bring a session back from the trash."""
    lib = library(request)
    return http_errors(lambda: lib.restore(sid).to_dict())


class Purged(BaseModel):
    """A session deleted from the trash for good."""

    id: str
    bytes: int
    """Disk space freed: its recording, thumbnail, crashed original and cached frame index."""


@router.post("/{sid}/purge", response_model=Purged)
def purge(sid: str, request: Request) -> dict[str, Any]:
    """Delete a session in the trash for good (no undo); 409 unless it is in the trash. Datasets
    built from it keep their frames."""
    lib = library(request)
    freed = http_errors(lambda: lib.purge(sid))
    return {"id": sid, "bytes": freed}


class ImportBody(Body):
    """Import an MCAP from the data directory's ``imports/`` folder: ours, or a ROS 2 bag with a
    topic mapping. ``path`` is relative to that folder (an absolute path inside it also works)."""

    path: str = Field(min_length=1, max_length=4096)
    color_topic: str | None = None
    depth_topic: str | None = None
    cmd_topic: str | None = None
    camera_info_topic: str | None = None
    robot_id: str = Field(default="imported", max_length=64)
    max_skew_ms: float = Field(default=20.0, gt=0, le=1000)
    jpeg_quality: int = Field(default=90, ge=1, le=100)


def import_source(imports: Path, name: str) -> Path:
    """The file ``name`` names inside ``imports``: 403 if it resolves anywhere else (``..``,
    an absolute path, a symlink out), 404 if there is no such file."""
    root = imports.resolve()
    if "\x00" in name:
        raise HTTPException(400, "the path contains a NUL byte")
    try:
        path = (root / name).resolve()
        is_file = path.is_file()
    except OSError as exc:  # a name or component too long for the file system, a loop of links
        raise HTTPException(422, f"bad path: {exc.strerror or exc}") from None
    if path != root and root not in path.parents:
        raise HTTPException(403, f"imports are read only from {root}; copy the file there and give its name")
    from server.curate.rosbag2 import is_bag_dir

    try:
        is_bag = not is_file and is_bag_dir(path)
    except OSError as exc:
        raise HTTPException(422, f"bad path: {exc.strerror or exc}") from None
    if not is_file and not is_bag:
        raise HTTPException(404, f"no file or rosbag2 folder {name[:200]!r} in {root}")
    return path


@router.post("/import", response_model=Imported)
async def import_session(body: ImportBody, request: Request) -> dict[str, Any]:
    """Import a file from ``imports/`` into a new session; 422 with the reason if it is damaged
    or its topics don't fit. The source file is only read."""
    from server.curate.importer import TopicMap, import_mcap

    lib = library(request)
    mapping = TopicMap(body.color_topic, body.depth_topic, body.cmd_topic, body.camera_info_topic)

    tracker = services_of(request).imports

    def go() -> dict[str, Any]:
        path = import_source(lib.paths.imports, body.path)
        report = tracker.begin(body.path)
        try:
            res = import_mcap(lib.paths, lib.catalog, path, mapping, robot_id=body.robot_id, max_skew_ms=body.max_skew_ms,
                              jpeg_quality=body.jpeg_quality, progress=report)  # fmt: skip
        finally:
            tracker.end(body.path)
        return res.to_dict()

    return await asyncio.to_thread(http_errors, go)
