"""Deploy: push a run's exported model to a robot, switch its mode, see which model drives,
and run closed-loop evaluations in the sim. See docs/deploy.md.

Pushes run on threads over the server's Zenoh session (``services.deploys``, a
:class:`server.link.model_push.DeployManager`); closed-loop evaluations are ``closedloop`` jobs of
the server's queue (:mod:`server.closedloop.worker`, each in its own process), written to
``<data>/closedloop/job-<id>/``. Every result folder under ``<data>/closedloop/`` (the jobs' and
the CLI's) is served by name under ``/api/deploy/results/{name}/``: its figures (the manifest,
each file as SVG, PDF or 300 dpi PNG, the zip) and its report.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field

from server.closedloop.results import FIGURES_DIR, FIGURES_ZIP, NAME_PATTERN, figure_manifest, result_dir, result_name

from server.catalog.jobs import JobRow, JobStatus
from server.routes import JobId, ServicesDep, check_robot_id, services_of
from server.routes.models import ControlView
from server.services import Services
from server.routes.body import Body

router = APIRouter(prefix="/api/deploy", tags=["deploy"])

ResultName = Annotated[str, PathParam(pattern=NAME_PATTERN, description="a closed-loop result: its folder under "
                                      "<data>/closedloop/ (job-<id> for the server's jobs, a timestamp for the CLI's)")]
FIGURE_TYPES = {"svg": "image/svg+xml", "pdf": "application/pdf", "png": "image/png"}


class PushRequest(Body):
    run_id: str = Field(min_length=1, max_length=200)
    backend: Literal["onnx", "onnx-int8fc", "openvino-bf16", "torchscript"] = "onnx"
    activate: bool = True


class ModeRequest(Body):
    mode: Literal["autopilot", "teleop", "stop"]


class ClosedLoopRequest(Body):
    run_ids: list[str] = Field(min_length=1, max_length=8)
    episodes: int = Field(5, ge=1, le=100)
    seconds: float = Field(60.0, gt=0, le=3600)
    worlds: list[str] | None = None
    suite: Literal["standard", "quick"] | None = None  # a named suite overrides episodes, seconds and worlds
    backend: Literal["onnx", "openvino", "torchscript", "auto"] = "onnx"  # the learned drivers' runtime
    expert: bool = True  # the expert drives the same episodes, as the reference
    # extra reference experts that see only this view, as drivers expert-<view> (robot_agent.sim.views)
    expert_views: list[Literal["camera", "camera-memory"]] = Field(default_factory=list, max_length=2)


def _runs_with_exports(s: Services, run_ids: list[str]) -> None:
    """404 unless every run is a folder under ``runs/`` with an exported model."""
    root = s.paths.runs.resolve()
    for r in run_ids:
        d = (s.paths.runs / r).resolve()
        if d.parent != root or not (d / "export").is_dir():
            raise HTTPException(404, f"run {r!r} has no exported model")


class DeployableRun(BaseModel):
    """A run with an exported model: its card's summary, file sizes, the last closed-loop figures."""

    run_id: str
    arch: str | None
    params: int | None
    dataset: str | None
    test_mae: float | None
    files: dict[str, int]
    """Exported file -> bytes."""
    variants: dict[str, dict[str, Any]]
    """Precision variant -> file, runtime, test MAE, its change, batch-5 time, deployable or why not."""
    closed_loop: dict[str, Any] | None


class RobotModel(BaseModel):
    """Which model drives a robot now and, if asked, what its model store holds."""

    robot_id: str
    alive: bool
    mode: str | None
    stop_reason: str | None
    autopilot: dict[str, Any] | None
    """The autopilot's part of the robot's state."""
    control: ControlView
    store: dict[str, Any] | None
    """The agent's answer: current model, installed models, an open transfer."""
    store_error: str | None


class PushView(BaseModel):
    """A model push (``server/link/model_push.py``)."""

    id: int
    robot_id: str
    run_id: str
    backend: str
    state: Literal["running", "done", "failed", "cancelled"]
    sent: int
    """Bytes sent, of ``size``."""
    size: int
    started_at: float
    finished_at: float | None
    error: str | None
    code: str | None
    result: dict[str, Any] | None
    fraction: float
    mb_per_s: float | None


class PushCancelled(BaseModel):
    cancelled: int


class ClosedLoopAsked(BaseModel):
    runs: list[str]
    episodes: int | None = None
    seconds: float | None = None
    worlds: list[str] | None = None


class ClosedLoopView(BaseModel):
    """A closed-loop evaluation as the deploy page shows it."""

    id: int
    """The job id (``/api/jobs/{id}`` has the job itself)."""
    state: JobStatus
    request: ClosedLoopAsked
    done: int
    """Episodes driven so far, of ``total`` (every model and the expert drive each one)."""
    total: int | None = None
    summary: dict[str, dict[str, Any]] | None = None
    """Driver -> aggregate figures, once done."""
    log_tail: str | None = None
    """The end of the job's log, if it failed."""
    result: str | None = None
    """Once done, the result's name (``/api/deploy/results/{result}/...``: figures, zip, report)."""


class FigureView(BaseModel):
    """One figure of a closed-loop result, as ``figures.json`` describes it."""

    name: str
    title: str
    caption: str
    files: dict[str, str]
    """Format (svg, pdf, png at 300 dpi) -> URL."""


class ResultFigures(BaseModel):
    """A closed-loop result's figures: what the Deploy page shows and offers to download."""

    result: str
    drivers: list[str]
    """The drivers compared (the runs and the expert), from ``summary.json``."""
    suite: str | None
    report: str
    """URL of the HTML report."""
    zip: str | None
    """URL of every figure in every format, zipped."""
    figures: list[FigureView]


def _closed_loop_view(s: Services, job: JobRow) -> ClosedLoopView:
    """A closed-loop job as the deploy page shows it: request, progress, aggregates when done."""
    from server.closedloop.worker import out_dir

    args, p = job.args, job.progress or {}
    summary = None
    if job.status == "done":
        data = _read(out_dir(s.paths.root, job.id) / "summary.json") or {}
        summary = {n: d["aggregate"] for n, d in (data.get("drivers") or {}).items()}
    asked = ClosedLoopAsked(runs=args.get("run_ids", []), episodes=args.get("episodes"), seconds=args.get("seconds"),
                            worlds=args.get("worlds"))
    return ClosedLoopView(id=job.id, state=job.status, request=asked, done=p.get("done", 0), total=p.get("total"),
                          summary=summary, log_tail=job.error if job.status == "failed" else None,
                          result=out_dir(s.paths.root, job.id).name if job.status == "done" else None)


def _closed_loop_job(s: Services, job_id: int) -> JobRow:
    from server.catalog import jobs as J
    from server.closedloop.worker import KIND

    job = J.get_job(s.catalog, job_id)
    if job is None or job.kind != KIND:
        raise HTTPException(404, f"no closed-loop evaluation {job_id}")
    return job


def _read(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


@router.get("/runs", response_model=list[DeployableRun])
def deployable_runs(request: Request) -> list[dict[str, Any]]:
    """Runs with an exported model: model card summary, file sizes, last closed-loop figures."""
    s = services_of(request)
    out = []
    root = s.paths.runs
    for d in sorted(root.iterdir() if root.exists() else [], key=lambda p: p.stat().st_mtime, reverse=True):
        export = d / "export"
        if not (export / "model.onnx").exists() and not (export / "model.ts").exists():
            continue
        card = _read(export / "model_card.json") or {}
        cl = _read(d / "closedloop.json")
        out.append({
            "run_id": d.name, "arch": card.get("arch"), "params": card.get("params"),
            "dataset": (card.get("dataset") or {}).get("id"),
            "test_mae": ((card.get("metrics") or {}).get("both") or {}).get("mae"),
            "files": {n: (export / n).stat().st_size for n in ("model.onnx", "model_int8fc.onnx", "model.ts") if (export / n).exists()},
            "variants": {k: {f: v.get(f) for f in ("file", "runtime", "inference_precision", "test_mae", "mae_delta_pct", "batch5_ms",
                                                     "deployable", "not_deployable_because")}
                         for k, v in (card.get("variants") or {}).items()},
            "closed_loop": None if cl is None else {"report": cl.get("report"), "result": result_name(s.paths.root, cl.get("report")),
                                                    **{k: (cl.get("aggregate") or {}).get(k) for k in (
                                                        "collisions_per_100m", "interventions", "driving_distance_m")}},
        })
    return out


@router.get("/robots/{robot_id}", response_model=RobotModel)
async def robot_model(robot_id: str, request: Request, store: bool = True) -> dict[str, Any]:
    """Which model drives the robot now (from its state) and, if asked, the models it has installed."""
    from server.link.model_push import DeployError, agent_models

    s = services_of(request)
    robot_id = check_robot_id(robot_id)
    robot = s.bridge.robot(robot_id, create=False)
    st = None if robot is None or robot.state is None else robot.state
    out: dict[str, Any] = {
        "robot_id": robot_id, "alive": bool(robot and robot.alive), "mode": None if st is None else st.mode,
        "stop_reason": None if st is None else st.stop_reason,
        "autopilot": None if st is None else (st.extra or {}).get("autopilot"),
        "control": s.control.status(robot_id), "store": None, "store_error": None,
    }
    if store and s.bridge.session is not None:
        try:
            out["store"] = await asyncio.to_thread(agent_models, s.bridge.session, robot_id, 2.0)
        except DeployError as exc:
            out["store_error"] = str(exc)
    return out


@router.post("/robots/{robot_id}/push", status_code=202, response_model=PushView)
def push(robot_id: str, body: PushRequest, request: Request) -> dict[str, Any]:
    """Start pushing a run's model to the robot; poll ``GET /api/deploy/pushes`` for progress."""
    from server.link.model_push import NotDeployable

    mgr = services_of(request).deploys
    try:
        return mgr.start(check_robot_id(robot_id), body.run_id, body.backend, body.activate).to_dict()
    except FileNotFoundError as exc:
        raise HTTPException(404, str(exc)) from None
    except (RuntimeError, NotDeployable) as exc:
        raise HTTPException(409, str(exc)) from None


@router.get("/pushes", response_model=list[PushView])
def pushes(request: Request, robot_id: str | None = None) -> list[dict[str, Any]]:
    mgr = services_of(request).deploys
    return mgr.list(robot_id)


@router.post("/pushes/{push_id}/cancel", response_model=PushCancelled)
def cancel_push(push_id: int, request: Request) -> dict[str, Any]:
    mgr = services_of(request).deploys
    if not mgr.cancel(push_id):
        raise HTTPException(404, f"no push {push_id}")
    return {"cancelled": push_id}


@router.post("/robots/{robot_id}/mode", response_model=ControlView)
def set_mode(robot_id: str, body: ModeRequest, request: Request) -> dict[str, Any]:
    """Switch between autopilot and teleop on behalf of the robot's operator.

    Autopilot needs the operator's browser as its dead-man switch (the server's 20 Hz command
    stream runs only while an operator holds the lease), so this is refused with no operator.
    """
    s = services_of(request)
    robot_id = check_robot_id(robot_id)
    hub = s.control
    if body.mode == "stop":
        return hub.estop(robot_id, "operator")
    ch = hub.channels.get(robot_id)
    if ch is None or ch.holder is None:
        raise HTTPException(409, "no operator holds this robot: open its Drive page first (autopilot needs the heartbeat)")
    hub.handle(robot_id, ch.holder, {"type": "intent", "intent": body.mode})
    snap = hub.status(robot_id)
    # Autopilot or not is the channel's flag; its `mode` is "stop" while the robot stands, so a
    # switch to teleop on a stopped robot is a success (it used to answer 501).
    if bool(snap.get("autopilot")) != (body.mode == "autopilot"):
        raise HTTPException(409, f"the control hub did not switch to {body.mode}: {snap.get('stop_reason') or 'refused'}")
    return snap


@router.post("/closedloop", status_code=202)
def start_closed_loop(body: ClosedLoopRequest, s: ServicesDep) -> ClosedLoopView:
    """Evaluate models closed-loop in held-out sim worlds: a ``closedloop`` job of the queue."""
    from server.closedloop.worker import KIND

    _runs_with_exports(s, body.run_ids)
    job = s.jobs.submit(KIND, {"run_ids": body.run_ids, "episodes": body.episodes, "seconds": body.seconds,
                               "worlds": body.worlds, "suite": body.suite, "backend": body.backend, "expert": body.expert,
                               "expert_views": list(dict.fromkeys(body.expert_views))})
    return _closed_loop_view(s, job)


@router.get("/closedloop")
def list_closed_loop(s: ServicesDep) -> list[ClosedLoopView]:
    from server.catalog import jobs as J
    from server.closedloop.worker import KIND

    return [_closed_loop_view(s, j) for j in J.list_jobs(s.catalog, limit=100) if j.kind == KIND]


@router.get("/closedloop/{job_id}")
def get_closed_loop(job_id: JobId, s: ServicesDep) -> ClosedLoopView:
    return _closed_loop_view(s, _closed_loop_job(s, job_id))


@router.get("/closedloop/{job_id}/report")
def closed_loop_report(job_id: JobId, s: ServicesDep) -> FileResponse:
    from server.closedloop.worker import out_dir

    _closed_loop_job(s, job_id)
    path = out_dir(s.paths.root, job_id) / "report.html"
    if not path.exists():
        raise HTTPException(404, "the evaluation has not finished")
    return FileResponse(path, media_type="text/html")


@router.get("/closedloop/{job_id}/figures.zip")
def closed_loop_figures(job_id: JobId, s: ServicesDep) -> FileResponse:
    """The report's figures (SVG, PDF, 300 dpi PNG) as one zip; the report links to it."""
    from server.closedloop.worker import out_dir

    _closed_loop_job(s, job_id)
    path = out_dir(s.paths.root, job_id) / FIGURES_ZIP
    if not path.exists():
        raise HTTPException(404, "the evaluation has not finished")
    return FileResponse(path, media_type="application/zip", filename=f"closedloop-{job_id}-figures.zip")


def _result(s: Services, name: str) -> tuple[Path, list[dict[str, Any]]]:
    """A result's folder and figure manifest; 404 for an unknown result or one without figures."""
    folder = result_dir(s.paths.root, name)
    if folder is None:
        raise HTTPException(404, f"no closed-loop result {name!r} (GET /api/deploy/closedloop lists the evaluations)")
    manifest = figure_manifest(folder)
    if manifest is None:
        raise HTTPException(404, f"closed-loop result {name!r} has no figures yet: it is still running, failed, or was "
                                 "written before figures were saved")
    return folder, manifest


@router.get("/results/{name}/figures")
def result_figures(name: ResultName, s: ServicesDep) -> ResultFigures:
    """The figures of a closed-loop result (rates with 95 % intervals, steering levels, every
    episode) with a URL per file and format, the zip and the report."""
    folder, manifest = _result(s, name)
    base = f"/api/deploy/results/{name}"
    summary = _read(folder / "summary.json") or {}
    figures = [FigureView(name=str(f.get("name", "")), title=str(f.get("title", "")), caption=str(f.get("caption", "")),
                          files={Path(str(x)).suffix.lstrip("."): f"{base}/figure/{x}" for x in f["files"]
                                 if Path(str(x)).suffix.lstrip(".") in FIGURE_TYPES})
               for f in manifest]
    suite = summary.get("suite")
    return ResultFigures(result=name, drivers=list(summary.get("drivers") or {}),
                         suite=suite.get("tag") if isinstance(suite, dict) else None, report=f"{base}/report",
                         zip=f"{base}/figures.zip" if (folder / FIGURES_ZIP).is_file() else None, figures=figures)


@router.get("/results/{name}/figure/{file}")
def result_figure_file(name: ResultName, file: str, s: ServicesDep) -> FileResponse:
    """One figure file of a result, as its manifest lists it (``rates.svg``, ``episode-00-office-1000.pdf``...)."""
    folder, manifest = _result(s, name)
    listed = {str(x) for f in manifest for x in f["files"]}
    path = folder / FIGURES_DIR / file
    if file not in listed or "/" in file or not path.is_file() or path.suffix.lstrip(".") not in FIGURE_TYPES:
        raise HTTPException(404, f"no figure file {file!r} in closed-loop result {name!r}")
    return FileResponse(path, media_type=FIGURE_TYPES[path.suffix.lstrip(".")], filename=f"{name}-{file}",
                        content_disposition_type="inline")


@router.get("/results/{name}/figures.zip")
def result_figures_zip(name: ResultName, s: ServicesDep) -> FileResponse:
    """Every figure of a result in SVG, PDF and 300 dpi PNG, as one zip."""
    folder, _ = _result(s, name)
    path = folder / FIGURES_ZIP
    if not path.is_file():
        raise HTTPException(404, f"closed-loop result {name!r} has no figures.zip")
    return FileResponse(path, media_type="application/zip", filename=f"closedloop-{name}-figures.zip")


@router.get("/results/{name}/report")
def result_report(name: ResultName, s: ServicesDep) -> FileResponse:
    """A result's self-contained HTML report (its "Download the figures" link is the zip above)."""
    folder = result_dir(s.paths.root, name)
    if folder is None or not (folder / "report.html").is_file():
        raise HTTPException(404, f"no closed-loop report {name!r}")
    return FileResponse(folder / "report.html", media_type="text/html")
