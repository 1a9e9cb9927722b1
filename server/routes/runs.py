"""Training runs: create (queues a training job), list, inspect, stream progress, evaluate, report,
export, cancel, compare. Never imports torch: the work happens in job processes.

Progress streams two ways: polling ``GET /api/runs/{id}/progress?offset=N`` (returns the new
JSON lines of progress.jsonl and the next byte offset) and ``WS /ws/runs/{id}/progress``.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
from pathlib import Path
from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse, HTMLResponse, Response
from pydantic import BaseModel, Field

from server.routes.body import Body
from server.auth import principal_from
from server.catalog import jobs as J
from server.catalog import runs as R
from server.catalog.jobs import JobRow
from server.catalog.runs import RunRow
from server.closedloop.results import result_name
from server.learn import service
from server.routes import services_of
from server.routes.models import Open, RunView

router = APIRouter(prefix="/api/runs", tags=["runs"])
ws_router = APIRouter(tags=["runs"])

ACTIVE = ("queued", "running")
PLOT_TYPES = {"svg": "image/svg+xml", "pdf": "application/pdf", "png": "image/png", "json": "application/json"}
FILES = {"report.html", "metrics.json", "metrics.csv", "config.json", "train_summary.json", "progress.jsonl", "best.pt",
         "closedloop.json", "dagger.json", "lineage.json",
         "export/model.onnx", "export/model.ts", "export/model_card.json", "export/model_card.md"}


UNSTAMPED = {"progress.jsonl", "best.pt"}
"""Files a run's ``stamp`` leaves out: they change while training, which the page follows otherwise."""


class Table(BaseModel):
    headers: list[str]
    rows: list[list[Any]]


class RunTables(Open):
    """The paper's Tables 2 and 3 of a run (and notes on what they hold)."""

    table2: Table
    table3: Table


class RunDetail(RunView, Open):
    """The run's row and what its folder holds (free-form JSON files as they are); with a
    ``metrics.json`` in no known layout, ``tables_error`` says so."""

    train_summary: dict[str, Any] | None
    metrics_full: dict[str, Any] | None
    """``metrics.json``: the evaluation's full metrics."""
    model_card: dict[str, Any] | None
    closedloop: dict[str, Any] | None
    dagger: dict[str, Any] | None
    lineage: dict[str, Any] | None
    tables: RunTables | None
    files: list[str]
    """Files to download from ``/api/runs/{id}/files/``."""
    figures: list[dict[str, Any]]
    """The figure manifest (``plots/figures.json``)."""
    stamp: str
    """Changes whenever a file the page shows changes (size or modification time of each, the
    figure manifest included; not the progress log nor the checkpoint): what the Run page's
    refresh compares."""
    jobs: list[JobRow]


class RunCreated(BaseModel):
    run: RunRow
    job: JobRow


class Comparison(Open):
    """Tables 2 and 3 of several runs side by side, and where the comparison was written (the
    learn layer's answer, :func:`server.learn.report.compare`, passed through whole)."""

    runs: list[str]
    table2: Table
    table3: Table
    notes: dict[str, list[str]]
    figures: list[dict[str, Any]]
    figures_dir: str
    html: str
    markdown: str
    """Tables 2 and 3 beside the paper's."""


class Progress(BaseModel):
    events: list[dict[str, Any]]
    """New lines of ``progress.jsonl``, as training wrote them."""
    offset: int
    """The byte offset to ask from next time."""


class Cancelled(BaseModel):
    cancelled: list[int]
    """The jobs asked to stop."""


class NewRun(Body):
    dataset_id: str = Field(min_length=1, max_length=128)
    model: Literal["netconemb", "netgated"] = "netconemb"
    preset: Literal["paper", "tiny"] = "paper"
    epochs: int = Field(200, ge=1, le=100_000)
    lr: float = Field(1e-4, ge=0)
    seed: int = 0
    patience: int = Field(0, ge=0)
    device: str = "auto"
    amp: Literal["auto", "bf16", "fp16", "off"] = "off"  # training precision: fp32 unless asked
    augment: list[Literal["mirror", "photometric"]] = Field(default_factory=list, max_length=2)  # server/learn/augment.py
    after: list[Literal["eval", "report", "export"]] = ["eval", "report"]
    timing_runs: int = Field(100, ge=1, le=10_000)  # timed inference passes (batch 5) during eval


def _operator(request: Request, why: str) -> None:
    if not principal_from(request).can("operator"):
        raise HTTPException(403, f"viewer role: {why}, which needs an operator")


def _submit(request: Request, kind: str, args: dict[str, Any], run_id: str) -> JobRow:
    return services_of(request).jobs.submit(kind, args, run_id)


def files_stamp(folder: Path, names: list[str]) -> str:
    """A short digest of the name, size and modification time of each of ``names`` in ``folder``."""
    h = hashlib.sha1()
    for name in names:
        try:
            st = (folder / name).stat()
        except OSError:
            continue
        h.update(f"{name}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


def _run_or_404(request: Request, run_id: str) -> tuple[RunRow, Path]:
    s = services_of(request)
    try:
        folder = service.run_dir(s.paths, run_id)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    run = R.get_run(s.catalog, run_id)
    if run is None:
        raise HTTPException(404, f"no run {run_id!r}")
    return run, folder


@router.get("")
def list_runs(request: Request) -> list[RunRow]:
    return R.list_runs(services_of(request).catalog)


@router.post("", status_code=201)
def create_run(request: Request, body: NewRun) -> RunCreated:
    s = services_of(request)
    cfg = body.model_dump(exclude={"dataset_id", "after", "timing_runs"})
    try:
        run = service.create_run(s.catalog, s.paths, body.dataset_id, **cfg)
    except FileNotFoundError as exc:
        raise HTTPException(404, str(exc)) from None
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    job = _submit(request, "train", {"run_id": run.id, "after": list(body.after), "timing_runs": body.timing_runs}, run.id)
    R.update_run(s.catalog, run.id, status="queued")
    queued = R.get_run(s.catalog, run.id)
    assert queued is not None
    return RunCreated(run=queued, job=job)


def _compare_name(request: Request, ids: str) -> tuple[list[Path], Path, str]:
    """The runs' folders, the comparison folder and the comparison's name for ``ids``: one name
    per set of runs, so that two comparisons at once do not write the same files."""
    names = [i for i in ids.split(",") if i]
    if not names:
        raise HTTPException(422, "give ids=RUN1,RUN2,...")
    folders = [_run_or_404(request, n)[1] for n in names]
    key = hashlib.sha1(",".join(names).encode()).hexdigest()[:12]
    return folders, services_of(request).paths.tmp / "compare", f"compare-{key}"


def _compare(request: Request, ids: str, formats: tuple[str, ...] = ("svg",)) -> dict[str, Any]:
    """The comparison of ``ids``, its figures drawn in ``formats`` only (the page shows SVG; PDF
    and 300 dpi PNG take most of the drawing time, so they are drawn when a download asks)."""
    from server.learn import report

    folders, out, name = _compare_name(request, ids)
    return report.compare(folders, out, name=name, formats=formats)


@router.get("/compare", response_model=Comparison)
def compare(request: Request, ids: str = Query(..., max_length=4096, description="comma-separated run ids")) -> dict[str, Any]:
    """Tables 2 and 3 of several runs side by side (writes the comparison: operators only)."""
    _operator(request, "comparing runs writes a report")
    return _compare(request, ids)


def _figure_zip(folder: Path, formats: str, prefix: str) -> Response:
    """The figure files of ``folder`` in the asked formats, zipped under ``prefix/``."""
    from server.learn import figures as F

    try:
        fmts = F.parse_formats(formats)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    paths = [p for p in folder.glob("*") if p.suffix.lstrip(".") in fmts] if folder.is_dir() else []
    if not paths:
        raise HTTPException(404, "no figures yet: evaluate the run and write its report first")
    return Response(F.zip_files(paths, prefix), media_type="application/zip",
                    headers={"Content-Disposition": f'attachment; filename="{prefix}.zip"'})


@router.get("/compare/figures.zip")
def compare_figures_zip(request: Request, ids: str = Query(..., description="comma-separated run ids"),
                        formats: str = "svg,pdf,png") -> Response:
    """The comparison's overlaid figures (loss, scatter, residuals) as a zip."""
    from server.learn import figures as F

    try:
        fmts = F.parse_formats(formats)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    res = _compare(request, ids, fmts)
    return _figure_zip(Path(res["figures_dir"]), formats, "compare-figures")


@router.get("/compare/figure/{name}")
def compare_figure(request: Request, name: str, ids: str = Query(..., description="comma-separated run ids")) -> FileResponse:
    """One figure file of the comparison last computed for ``ids`` (GET /api/runs/compare first)."""
    _, out, cname = _compare_name(request, ids)
    path = out / f"{cname}-figures" / name
    if "/" in name or ".." in name or name.rsplit(".", 1)[-1] not in PLOT_TYPES or not path.is_file():
        raise HTTPException(404, f"no figure {name!r} for these runs: open the comparison first")
    return FileResponse(path, media_type=PLOT_TYPES[name.rsplit(".", 1)[-1]])


@router.get("/compare.html", response_class=HTMLResponse)
def compare_html(request: Request, ids: str = Query(..., max_length=4096)) -> HTMLResponse:
    _operator(request, "comparing runs writes a report")
    res = _compare(request, ids)
    return HTMLResponse(Path(res["html"]).read_text(encoding="utf-8"))


@router.get("/{run_id}", response_model=RunDetail)
def get_run(request: Request, run_id: str) -> dict[str, Any]:
    from server.learn import report

    run, folder = _run_or_404(request, run_id)
    s = services_of(request)
    out = run.to_dict()
    for key, rel in (("train_summary", "train_summary.json"), ("metrics_full", "metrics.json"), ("model_card", "export/model_card.json")):
        p = folder / rel
        out[key] = json.loads(p.read_text()) if p.exists() else None
    for key, rel in (("closedloop", "closedloop.json"), ("dagger", "dagger.json"), ("lineage", "lineage.json")):
        p = folder / rel
        out[key] = json.loads(p.read_text()) if p.exists() else None
    if isinstance(out["closedloop"], dict):  # where its figures are served (/api/deploy/results/{result}/...)
        out["closedloop"]["result"] = result_name(s.paths.root, out["closedloop"].get("report"))
    out["tables"] = None
    if out["metrics_full"]:
        try:
            out["tables"] = report.run_tables(out["metrics_full"])
        except (KeyError, TypeError, ValueError) as exc:  # a metrics.json neither scoring wrote: say so, don't 500
            out["tables_error"] = f"metrics.json is not in a known layout ({type(exc).__name__}: {exc}); rescore with Evaluate"
    out["files"] = sorted(f for f in FILES if (folder / f).exists()) + sorted(f"plots/{p.name}" for p in (folder / "plots").glob("*.svg"))
    manifest = folder / "plots" / "figures.json"
    out["figures"] = json.loads(manifest.read_text()) if manifest.exists() else []
    # Not progress.jsonl (streamed on its own, rewritten every step) nor the checkpoint.
    out["stamp"] = files_stamp(folder, [*(f for f in out["files"] if f not in UNSTAMPED), "plots/figures.json"])
    out["jobs"] = J.list_jobs(s.catalog, run_id=run_id, limit=20)
    return out


@router.get("/{run_id}/progress", response_model=Progress)
def progress(request: Request, run_id: str, offset: int = Query(0, ge=0)) -> dict[str, Any]:
    _, folder = _run_or_404(request, run_id)
    events, nxt = service.read_progress(folder, offset)
    return {"events": events, "offset": nxt}


@router.post("/{run_id}/cancel", response_model=Cancelled)
def cancel(request: Request, run_id: str) -> dict[str, Any]:
    _run_or_404(request, run_id)
    s = services_of(request)
    active = [j for j in J.list_jobs(s.catalog, run_id=run_id) if j.status in ACTIVE]
    for j in active:
        s.jobs.cancel(j.id)
    return {"cancelled": [j.id for j in active]}


class DaggerRequest(Body):
    """``steerlab dagger`` from the Runs page; fields as in :class:`server.dagger.loop.DaggerConfig`."""

    iterations: int = Field(3, ge=1, le=50)
    suite: Literal["standard", "quick"] = "standard"
    rollouts: int = Field(8, ge=1, le=100)
    seconds: float = Field(60.0, gt=0, le=3600)
    epochs: int = Field(20, ge=1, le=10_000)
    beta0: float = Field(0.5, ge=0, le=1)
    decay: float = Field(0.5, ge=0, le=1)
    amp: Literal["off", "bf16", "fp16", "auto"] | None = None
    backend: Literal["onnx", "openvino", "torchscript", "auto"] = "onnx"
    dataset_rate_hz: float | None = Field(10.0, gt=0, le=1000)
    record_suites: bool = True  # the suite's episodes as sessions (about 6 GB per standard suite)
    expert_view: Literal["full", "camera", "camera-memory"] = "full"  # what the roll-outs' expert perceives (labels, mixing)
    prune_datasets: bool = False  # keep one aggregate on disk at a time (cards kept to rebuild the others)


@router.post("/{run_id}/dagger", status_code=202)
def start_dagger(request: Request, run_id: str, body: DaggerRequest) -> JobRow:
    """Queue automated DAgger from this run (job kind ``dagger``): roll-outs, expert labels, retraining, suite."""
    from server.dagger.loop import DaggerConfig, new_dagger_id

    _, folder = _run_or_404(request, run_id)
    if not ((folder / "best.pt").exists() or (folder / "last.pt").exists()):
        raise HTTPException(409, "the run has no checkpoint yet")
    try:
        cfg = DaggerConfig(from_run=run_id, dagger_id=new_dagger_id(), **body.model_dump())
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    from dataclasses import asdict

    return _submit(request, "dagger", asdict(cfg), run_id)


@router.get("/{run_id}/dagger.svg")
def dagger_svg(request: Request, run_id: str) -> Any:
    """The run's DAgger curve (collisions per 100 m per iteration, with intervals, against the expert)."""
    from fastapi.responses import Response

    from server.closedloop.curve import curve_svg

    _, folder = _run_or_404(request, run_id)
    p = folder / "dagger.json"
    if not p.exists():
        raise HTTPException(404, f"run {run_id} is not part of a DAgger chain")
    d = json.loads(p.read_text())
    return Response(curve_svg(d["curve"], d.get("expert")), media_type="image/svg+xml")


@router.post("/{run_id}/{action}", status_code=202)
def act(request: Request, run_id: str, action: Literal["resume", "eval", "report", "export"]) -> JobRow:
    """Queue a job for the run: resume training, evaluate, write the report, or export."""
    run, folder = _run_or_404(request, run_id)
    s = services_of(request)
    if any(j.status in ACTIVE for j in J.list_jobs(s.catalog, run_id=run_id)):
        raise HTTPException(409, f"run {run_id} already has a queued or running job")
    if action in ("eval", "export") and not ((folder / "best.pt").exists() or (folder / "last.pt").exists()):
        raise HTTPException(409, "the run has no checkpoint yet")
    kind = "train" if action == "resume" else action
    job = _submit(request, kind, {"run_id": run_id, "after": ["eval", "report"] if action == "resume" else []}, run_id)
    if action == "resume":
        R.update_run(s.catalog, run_id, status="queued")
    return job


@router.get("/{run_id}/report.html", response_class=HTMLResponse)
def report_html(request: Request, run_id: str, refresh: bool = False) -> HTMLResponse:
    """The self-contained report (written now if missing, once; ``refresh`` rewrites it and is
    an operator's: a viewer's GET must not make the server write at will)."""
    from server.learn.report import write_report

    if refresh:
        _operator(request, "refreshing a report rewrites it")
    _, folder = _run_or_404(request, run_id)
    path = folder / "report.html"
    if refresh or not path.exists():
        write_report(folder)
    return HTMLResponse(path.read_text(encoding="utf-8"), headers={"Content-Disposition": f'inline; filename="{run_id}-report.html"'})


@router.get("/{run_id}/figures.zip")
def figures_zip(request: Request, run_id: str, formats: str = "svg,pdf,png") -> Response:
    """Every figure of the run (SVG, PDF, 300 dpi PNG, or the asked ``formats``) as one zip."""
    _, folder = _run_or_404(request, run_id)
    return _figure_zip(folder / "plots", formats, f"{run_id}-figures")


@router.get("/{run_id}/files/{name:path}")
def run_file(request: Request, run_id: str, name: str) -> FileResponse:
    _, folder = _run_or_404(request, run_id)
    allowed = name in FILES or (name.startswith("plots/") and name.rsplit(".", 1)[-1] in PLOT_TYPES and "/" not in name[6:]
                                and ".." not in name)
    path = folder / name
    if not allowed or not path.is_file():
        raise HTTPException(404, f"no file {name!r} in run {run_id}")
    media = {**PLOT_TYPES, "csv": "text/csv", "html": "text/html", "md": "text/markdown"}
    return FileResponse(path, media_type=media.get(path.suffix.lstrip("."), "application/octet-stream"),
                        filename=f"{run_id}-{path.name}")


@ws_router.websocket("/ws/runs/{run_id}/progress")
async def progress_ws(websocket: WebSocket, run_id: str) -> None:
    """Send every progress event (from ``?offset=``), then new ones as training appends them.

    The handler ends when the client goes (or the server shuts down): a reader task waits on
    the socket while the loop polls the file, so a page left open and closed costs nothing.
    A bad ``offset`` (not a non-negative integer below 2**63) closes with 1008.
    """
    s = getattr(websocket.app.state, "services", None)
    if s is None:
        await websocket.close(code=1013)
        return
    raw = websocket.query_params.get("offset", "0") or "0"
    try:
        folder = service.run_dir(s.paths, run_id)
        offset = int(raw) if raw.isascii() and raw.isdigit() and len(raw) < 19 else -1
        if offset < 0:
            raise ValueError(f"bad offset {raw[:32]!r}")
    except ValueError as exc:
        await websocket.accept()  # then close: the client sees the code and the reason
        await websocket.close(code=1008, reason=str(exc)[:120])
        return
    await websocket.accept()
    gone = asyncio.ensure_future(_until_disconnect(websocket))
    try:
        while not gone.done():
            events, offset = await asyncio.to_thread(service.read_progress, folder, offset)
            if events:
                await websocket.send_json({"events": events, "offset": offset})
            await asyncio.wait({gone}, timeout=PROGRESS_POLL_S)
    except (WebSocketDisconnect, RuntimeError, OSError):
        pass  # the client went while we were sending
    finally:
        gone.cancel()


PROGRESS_POLL_S = 0.5


async def _until_disconnect(ws: WebSocket) -> None:
    """Read (and ignore) what the client sends until it disconnects."""
    while True:
        msg = await ws.receive()
        if msg.get("type") == "websocket.disconnect":
            return
