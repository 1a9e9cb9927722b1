"""The job process for the Learn stage: ``python -m server.learn.worker KIND --data-dir D --job-id N --args JSON``.

Kinds: ``train`` (then optionally eval / report / export, from ``args["after"]``), ``eval``,
``report`` and ``export``; each takes ``args["run_id"]``. Progress goes to stdout as
``@progress`` lines (see server.jobs.progress) and, for training, to ``runs/<id>/progress.jsonl``.
SIGTERM stops training at the next step with a resumable checkpoint and exit status 3.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from server.catalog import Catalog
from server.catalog import runs as R
from server.catalog.jobs import JobRow
from server.jobs import progress as P
from server.learn import service
from server.settings import DataDir

STATUS_OF = {"done": "trained", "stopped": "stopped", "early_stopped": "trained", "cancelled": "cancelled"}


def do_train(catalog: Catalog, paths: DataDir, run_id: str, stop: threading.Event) -> str:
    from server.learn.config import TrainConfig
    from server.learn.train import train

    folder = service.run_dir(paths, run_id)
    cfg = TrainConfig.from_dict(json.loads((folder / "config.json").read_text()))
    R.update_run(catalog, run_id, status="training")
    last_step = [0.0]

    def on_event(ev: dict[str, Any]) -> None:
        # Step events are thinned to four a second; only step events count towards that, so a run
        # whose epochs take less than 0.25 s still shows its steps between the epoch events.
        now = time.monotonic()
        if ev["type"] != "step":
            P.emit(ev)
        elif now - last_step[0] > 0.25:
            P.emit(ev)
            last_step[0] = now
        if ev["type"] == "epoch" and ev["best"]:
            R.update_run(catalog, run_id, epochs_done=ev["epoch"] + 1, best_val_loss=ev["val_loss"], best_epoch=ev["epoch"])
        elif ev["type"] == "epoch":
            R.update_run(catalog, run_id, epochs_done=ev["epoch"] + 1)

    summary = train(cfg, folder, resume=True, on_event=on_event, should_stop=stop.is_set)
    note = "early stopped" if summary["status"] == "early_stopped" else None
    R.update_run(catalog, run_id, status=STATUS_OF[summary["status"]], epochs_done=summary["epochs_done"], note=note)
    status: str = summary["status"]
    return status


# The run's status while each later stage works; the Run page shows it as it happens.
STAGE_STATUS = {"eval": "evaluating", "report": "writing report", "export": "exporting"}


def _run_status(catalog: Catalog, run_id: str) -> str | None:
    """The run's status in the catalog, None without a row (a run folder copied in alone)."""
    run = R.get_run(catalog, run_id)
    return run.status if run is not None else None


def _stage(catalog: Catalog | None, paths: DataDir, run_id: str, phase: str) -> str | None:
    """Announce a stage on the job's progress, in progress.jsonl and in the run's status;
    return the status the run had before, to restore when the stage does not change it."""
    P.emit({"type": "phase", "phase": phase})
    service.append_progress(service.run_dir(paths, run_id), {"type": "phase", "phase": phase})
    if catalog is None:
        return None
    before = _run_status(catalog, run_id)
    R.update_run(catalog, run_id, status=STAGE_STATUS[phase])
    return before


def _stage_done(catalog: Catalog | None, paths: DataDir, run_id: str, phase: str, status: str | None) -> None:
    service.append_progress(service.run_dir(paths, run_id), {"type": "phase_end", "phase": phase})
    if catalog is not None and status is not None:
        R.update_run(catalog, run_id, status=status)


def do_eval(catalog: Catalog, paths: DataDir, run_id: str, args: dict[str, Any]) -> dict[str, Any]:
    """Evaluate (or rescore) the run's best checkpoint, store its numbers in the catalog, refresh report and card."""
    _stage(catalog, paths, run_id, "eval")
    metrics = evaluate_and_refresh(service.run_dir(paths, run_id), args, on_phase=lambda ph: P.emit({"type": "phase", "phase": ph}))
    R.update_run(catalog, run_id, metrics=service.metrics_summary(metrics))
    _stage_done(catalog, paths, run_id, "eval", "evaluated")
    return metrics


def evaluate_and_refresh(folder: Path, args: dict[str, Any], on_phase: Callable[[str], None] | None = None,
                         on_frames: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """``evaluate`` with a job's ``args``, then :func:`refresh_after_eval`.

    ``args`` may set ``device``, ``amp`` / ``timing_amp`` ("off" = fp32, the default),
    ``timing_runs`` (default 100), ``warmup`` (10) and ``ablation_spaces`` (["normalized"]).
    """
    from server.learn.evaluate import evaluate

    metrics = evaluate(folder, device=str(args.get("device", "auto")), amp=str(args.get("amp", "off")),
                       timing_amp=str(args.get("timing_amp", "off")), timing_runs=int(args.get("timing_runs", 100)),
                       warmup=int(args.get("warmup", 10)), ablation_spaces=tuple(args.get("ablation_spaces", ["normalized"])),
                       on_phase=on_phase, on_frames=on_frames)
    refresh_after_eval(folder, metrics)
    return metrics


def refresh_after_eval(folder: Path, metrics: dict[str, Any]) -> None:
    """Rewrite the report and the model card where they exist, so none quotes metrics from an older scoring."""
    from server.learn.model_export import refresh_card
    from server.learn.report import write_report

    if (folder / "report.html").exists():
        write_report(folder)
    refresh_card(folder, metrics)


def do_report(paths: DataDir, run_id: str, catalog: Catalog | None = None) -> None:
    from server.learn.report import write_report

    before = _stage(catalog, paths, run_id, "report")
    write_report(service.run_dir(paths, run_id))
    _stage_done(catalog, paths, run_id, "report", before)


def do_export(paths: DataDir, run_id: str, catalog: Catalog | None = None) -> None:
    from server.learn.model_export import export_run

    before = _stage(catalog, paths, run_id, "export")
    export_run(service.run_dir(paths, run_id))
    _stage_done(catalog, paths, run_id, "export", before)


def on_job_failed(catalog: Catalog, job: JobRow, rc: int) -> None:
    """The queue's hook for a ``train`` process that died without marking its run (kill -9, out
    of memory): mark the run failed, or cancelled when the job was cancelled while its process
    was gone (``rc`` is then ``EXIT_CANCELLED``). Its last checkpoint stays, so the run can be
    resumed."""
    run_id = job.run_id
    if not run_id:
        return
    run = R.get_run(catalog, run_id)
    if run is None or run.status in ("done", "evaluated", "failed", "cancelled"):
        return
    if rc == P.EXIT_CANCELLED:
        R.update_run(catalog, run_id, status="cancelled", note=f"training job {job.id} cancelled while no server ran")
    else:
        R.update_run(catalog, run_id, status="failed", note=f"training job {job.id} ended with code {rc}")


def main(argv: list[str] | None = None) -> int:
    ns = P.parse_job_args("python -m server.learn.worker", ["train", "eval", "report", "export"], argv)
    args = ns.args
    paths = DataDir(ns.data_dir)
    catalog = Catalog(paths.catalog)
    run_id = args["run_id"]
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        steps = [ns.kind] if ns.kind != "train" else ["train", *args.get("after", [])]
        for step in steps:
            if stop.is_set():
                return P.EXIT_CANCELLED
            if step == "train":
                if do_train(catalog, paths, run_id, stop) == "cancelled":
                    return P.EXIT_CANCELLED
            elif step == "eval":
                do_eval(catalog, paths, run_id, args)
            elif step == "report":
                do_report(paths, run_id, catalog)
            elif step == "export":
                do_export(paths, run_id, catalog)
            else:
                raise ValueError(f"unknown step {step!r}")
        P.emit({"type": "done", "steps": steps})
        return P.EXIT_DONE
    except Exception as exc:  # the queue records the log tail; mark the run too
        if ns.kind == "train" or _run_status(catalog, run_id) in STAGE_STATUS.values():
            R.update_run(catalog, run_id, status="failed", note=f"{type(exc).__name__}: {exc}")
        raise
    finally:
        catalog.close()


if __name__ == "__main__":
    sys.exit(main())
