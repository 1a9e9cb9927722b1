"""``/api/datasets``: build and export (as background jobs), list, show, preview and delete datasets.

A build runs as a ``dataset_build`` job of the server's JobQueue, an export as a
``dataset_export`` job (each its own process, progress in the job row); ``POST`` answers at once
with a job id to poll at ``/api/datasets/jobs/{id}``. ``DELETE`` removes a dataset in the request
(:mod:`server.datasets.delete`), or refuses with 409 while runs or jobs use it.
"""

from __future__ import annotations

import re
from functools import partial
from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Query, Request, Response
from pydantic import BaseModel, Field

from server.catalog.jobs import JobRow, JobStatus
from server.routes import http_errors, library, services_of
from server.routes.body import Body
from server.routes.models import Open

router = APIRouter(prefix="/api/datasets", tags=["datasets"])

Shift = float | Literal["auto"]
"""A latency shift in ms, or ``"auto"``: each session's measured response lag."""


class DatasetBase(BaseModel):
    """A row of the datasets (``server/catalog/datasets.py``)."""

    id: str
    name: str
    hash: str
    """The content hash a rebuild from the card reproduces."""
    frames: int
    path: str
    """The folder, relative to the data directory."""
    created_at: str | None
    sessions: list[str]


class DatasetItem(DatasetBase):
    """A dataset in the list: its card's counts, split and shift."""

    counts: dict[str, Any]
    split: dict[str, Any]
    latency_shift_ms: Shift
    runs: list[str]
    """The runs that use it: deleting it then has to be forced (they stay, but cannot be retrained
    or evaluated on it)."""


class DatasetDeleted(BaseModel):
    """A deleted dataset (:class:`server.datasets.delete.Deleted`)."""

    id: str
    path: str
    """The folder it had, relative to the data directory (now removed)."""
    frames: int
    bytes: int
    """The size of the files removed."""
    runs: list[str]
    """Runs that used it and still name it (a forced deletion)."""
    folder_missing: bool
    """The folder was already gone; only the row was removed."""
    leftover: str | None
    """A trashed folder that could not be removed yet (the server removes it at its next start)."""


class DatasetView(DatasetBase):
    card: dict[str, Any]
    """The dataset card (``card.json``): sources, split, counts, label distribution, stats."""


class BuildJob(BaseModel):
    """A dataset build or export job: status and progress (``done`` of ``total`` ``unit``)."""

    id: int
    kind: str
    """``dataset_build`` or ``dataset_export``."""
    status: JobStatus
    error: str | None
    done: int | None
    total: int | None
    unit: str
    """What ``done`` and ``total`` count: frames, or images (the LeRobot export: colour, then depth)."""
    format: str | None
    """An export's format."""
    path: str | None
    """An export's folder, once written."""
    dataset_id: str | None
    """Once built."""
    hash: str | None
    created_at: str | None


class PreviewSession(BaseModel):
    id: str
    frames_before: int
    frames_after: int


class Preview(BaseModel):
    """What a build would hold, before and after the latency shift."""

    frames_before: int
    frames_after: int
    dropped: int
    changed: int
    sessions: list[PreviewSession]
    before: dict[str, int]
    after: dict[str, int]
    shift_ms: Shift


class DatasetExport(Open):
    """An export already written (``existing``), or the job now writing it (``job``, to poll at
    ``GET /api/datasets/jobs/{id}``)."""

    format: str
    path: str
    frames: int
    existing: bool
    job: BuildJob | None


class BuildBody(Body):
    sessions: list[str] = Field(min_length=1)
    name: str = Field(default="", max_length=200)
    split: str = Field(default="block", description="block | random")
    seed: int = 0
    block_s: float = Field(default=3.0, gt=0, le=600)
    latency_shift_ms: float | None = Field(default=None, ge=0, le=2000,
                                           description="null: each session's measured response lag (auto)")
    image_size: int = Field(default=240, ge=16, le=1024)
    label: Literal["applied", "expert"] = Field(default="applied", description="applied command, or the sim expert's action")
    include_stopped: bool = Field(default=False, description="keep frames where the robot stood still")
    include_autopilot: bool = Field(default=False, description="keep frames an autopilot drove")
    max_rate_hz: float | None = Field(default=None, gt=0, le=1000,
                                      description="keep at most this many frames per second of each session; null: all")


def _check(lib: Any, body: BuildBody) -> list[str]:
    """Resolve and check the sessions now, so that mistakes are a 4xx, not a failed job."""
    from server.datasets.split import MODES

    if body.split not in MODES:
        raise HTTPException(422, f"unknown split mode {body.split!r}; use one of {list(MODES)}")
    ids = []
    for sid in body.sessions:
        row = http_errors(partial(lib.session, sid))
        if row.status == "recording":
            raise HTTPException(409, f"session {row.id} is still recording")
        idx = http_errors(partial(lib.index, row))  # missing/corrupt file -> 404/422 now
        if getattr(body, "label", "applied") == "expert":
            from server.datasets.build import BuildError, expert_labels

            try:
                expert_labels(row.id, idx)
            except BuildError as exc:
                raise HTTPException(422, str(exc)) from None
        ids.append(row.id)
    if len(set(ids)) != len(ids):
        raise HTTPException(422, "a session is listed twice")
    return ids


def _job_view(job: JobRow) -> dict[str, Any]:
    p = job.progress or {}
    end = p.get("type") == "end"
    return {
        "id": job.id, "kind": job.kind, "status": job.status, "error": job.error,
        "done": p.get("done", p.get("frames") if end else 0), "total": p.get("total", p.get("frames")),
        "unit": p.get("unit", "frames") if not end else "frames",
        "format": job.args.get("format"), "path": p.get("path") if end else None,
        "dataset_id": p.get("dataset_id", job.args.get("dataset_id")), "hash": p.get("hash"), "created_at": job.created_at,
    }  # fmt: skip


@router.get("", response_model=list[DatasetItem])
def list_datasets(request: Request) -> list[dict[str, Any]]:
    """Every dataset in the catalog, without its card, with the runs that use it."""
    from server.catalog import datasets as D
    from server.datasets.delete import runs_by_dataset

    s = services_of(request)
    rows = D.list_datasets(s.catalog)
    used = runs_by_dataset(s.paths, s.catalog, rows)
    return [{**r.to_dict(with_card=False), "runs": used[r.id]} for r in rows]


@router.post("", response_model=BuildJob)
def build(body: BuildBody, request: Request) -> dict[str, Any]:
    """Start a build; returns the job to poll."""
    from server.datasets.build import BuildConfig
    from server.datasets.worker import KIND

    s = services_of(request)
    lib = library(request)
    ids = _check(lib, body)
    cfg = BuildConfig(sessions=ids, name=body.name, split=body.split, seed=body.seed, block_s=body.block_s,
                      latency_shift_ms=body.latency_shift_ms, image_size=body.image_size,
                      include_stopped=body.include_stopped, label=body.label, max_rate_hz=body.max_rate_hz,
                      modes=["teleop", "autopilot"] if body.include_autopilot else None)  # fmt: skip
    return _job_view(s.jobs.submit(KIND, cfg.to_dict()))


@router.get("/jobs", response_model=list[BuildJob])
def build_jobs(request: Request) -> list[dict[str, Any]]:
    """Recent dataset builds and exports (queued, running, finished)."""
    from server.catalog import jobs as J
    from server.datasets.worker import EXPORT_KIND, KIND

    return [_job_view(j) for j in J.list_jobs(services_of(request).catalog, limit=50) if j.kind in (KIND, EXPORT_KIND)]


@router.get("/jobs/{job_id}", response_model=BuildJob)
def build_job(job_id: str, request: Request) -> dict[str, Any]:
    """One dataset build or export job."""
    from server.catalog import jobs as J
    from server.datasets.worker import EXPORT_KIND, KIND

    numeric = job_id.isascii() and job_id.isdigit() and int(job_id) < 2**63  # SQLite INTEGER range
    job = J.get_job(services_of(request).catalog, int(job_id)) if numeric else None
    if job is None or job.kind not in (KIND, EXPORT_KIND):
        raise HTTPException(404, f"no dataset job {job_id}")
    return _job_view(job)


class PreviewBody(Body):
    sessions: list[str] = Field(min_length=1)
    latency_shift_ms: float | None = Field(default=None, ge=0, le=2000,
                                           description="null: each session's measured response lag (auto)")


@router.post("/preview", response_model=Preview)
def preview(body: PreviewBody, request: Request) -> dict[str, Any]:
    """Frames and label distribution a build would have, before and after the latency shift."""
    lib = library(request)
    from server.curate.labels import histogram

    total: dict[str, Any] = {"frames_before": 0, "frames_after": 0, "dropped": 0, "changed": 0, "sessions": []}
    before: dict[str, int] = histogram([])  # type: ignore[arg-type]
    after = dict(before)
    from server.datasets.build import auto_shift_ms

    def shift_of(sid: str) -> float:
        if body.latency_shift_ms is not None:
            return body.latency_shift_ms
        row = lib.session(sid)
        return auto_shift_ms(row, lib.index(row))

    def shifted(sid: str) -> dict[str, Any]:
        return lib.label_shift(lib.session(sid), shift_of(sid))  # type: ignore[no-any-return]

    for sid in body.sessions:
        eff = http_errors(partial(shifted, sid))
        for k in ("frames_before", "frames_after", "dropped", "changed"):
            total[k] += eff[k]
        for k in before:
            before[k] += eff["before"][k]
            after[k] += eff["after"][k]
        total["sessions"].append({"id": lib.session(sid).id, **{k: eff[k] for k in ("frames_before", "frames_after")}})
    return {**total, "before": before, "after": after, "shift_ms": body.latency_shift_ms if body.latency_shift_ms is not None else "auto"}


@router.get("/{dataset_id}", response_model=DatasetView)
def show(dataset_id: str, request: Request) -> dict[str, Any]:
    from server.catalog import datasets as D

    s = services_of(request)
    row = D.get(s.catalog, dataset_id)
    if row is None:
        found = D.find(s.catalog, dataset_id)
        if len(found) != 1:
            raise HTTPException(404, f"no dataset {dataset_id!r}")
        row = found[0]
    return row.to_dict()


DATASET_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
"""What a dataset id looks like (``ds-<UTC time>-<hex>`` from a build); anything else is a 422."""


@router.delete("/{dataset_id}", response_model=DatasetDeleted)
def delete(dataset_id: str, request: Request,
           force: bool = Query(False, description="delete even though runs use it (never while a job needs it)")) -> dict[str, Any]:
    """Delete a dataset: its catalog row, then its folder (through ``<data>/trash/datasets/``).

    Operators only (403 for a viewer). The whole id, not a prefix: a deletion cannot be undone.
    404 for an unknown id, 422 for one that cannot be a dataset id; 409 with the reason while a
    queued or running job needs it, or while runs use it and ``force`` is not set (the answer
    names them). Recordings and exports are not touched.
    """
    from server.auth import principal_from
    from server.datasets.delete import DatasetNotFound, DeleteRefused, delete_dataset

    if not principal_from(request).can("operator"):
        raise HTTPException(403, "viewer role: deleting a dataset needs an operator")
    if not DATASET_ID.match(dataset_id):
        raise HTTPException(422, f"{dataset_id[:80]!r} is not a dataset id: letters, digits, '.', '_' and '-', at most 128")
    s = services_of(request)
    try:
        return delete_dataset(s.paths, s.catalog, dataset_id, force=force).to_dict()
    except DatasetNotFound as exc:
        raise HTTPException(404, str(exc)) from None
    except DeleteRefused as exc:
        raise HTTPException(409, str(exc)) from None
    except OSError as exc:
        raise HTTPException(409, f"dataset {dataset_id} was not deleted: its folder could not be moved ({exc})") from None


class ExportBody(Body):
    format: str = Field(default="lerobot", description="lerobot | numpy")


@router.post("/{dataset_id}/export", response_model=DatasetExport)
def export(dataset_id: str, body: ExportBody, request: Request, response: Response) -> dict[str, Any]:
    """Export to ``<data>/exports/<id>-<format>/`` (LeRobot v3.0 or NumPy/PNG) as a job
    (``dataset_export``, 202; poll ``GET /api/datasets/jobs/{id}`` for frames done of total), or
    200 with the folder when it is already written. A second request while the job is queued or
    running gets the same job."""
    from server.catalog import jobs as J
    from server.datasets.export_lerobot import ExportUnavailable
    from server.datasets.exports import check_format, export_folder
    from server.datasets.files import require_files
    from server.datasets.worker import EXPORT_KIND

    s = services_of(request)
    row = show(dataset_id, request)
    summary = {"format": body.format, "frames": row["frames"]}
    try:
        check_format(body.format)
        out = export_folder(s.paths, row["id"], body.format)
        if out.exists():
            return {**summary, "path": str(out), "existing": True, "job": None}
        require_files(s.paths.root / row["path"])
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    except ExportUnavailable as exc:
        raise HTTPException(501, str(exc)) from None
    except FileNotFoundError as exc:
        raise HTTPException(404, str(exc)) from None
    args = {"dataset_id": row["id"], "format": body.format}
    active = [j for status in ("running", "queued") for j in J.list_jobs(s.catalog, status=status)
              if j.kind == EXPORT_KIND and j.args == args]
    job = active[0] if active else s.jobs.submit(EXPORT_KIND, args)
    response.status_code = 202
    return {**summary, "path": str(out), "existing": False, "job": _job_view(job)}
