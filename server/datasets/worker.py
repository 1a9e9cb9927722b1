"""The job processes of dataset builds and exports:
``python -m server.datasets.worker dataset_build|dataset_export --data-dir D --job-id N --args JSON``.

``dataset_build``: ``args`` is a :class:`~server.datasets.build.BuildConfig` as a dict. Progress
goes to stdout as ``@progress`` lines (see :mod:`server.jobs.progress`): ``{"type": "build",
"done", "total"}``, then ``{"type": "end", "dataset_id", "hash", "frames"}``.

``dataset_export``: ``args`` is ``{"dataset_id", "format"}`` (``lerobot`` or ``numpy``); it writes
``<data>/exports/<id>-<format>/`` and reports ``{"type": "export", "done", "total", "unit"}``
(frames; the LeRobot export counts images, colour then depth), then ``{"type": "end", "format",
"path", "frames"}``. A folder already exported is not written again (its end record says
``existing``).

SIGTERM cancels either at its next step (the temporary folder is removed) and exits with status 3.
"""

from __future__ import annotations

import shutil
import signal
import sys
import threading
import time
from typing import Callable

from server.catalog import Catalog
from server.curate.library import Library
from server.datasets.build import BuildConfig, build_dataset
from server.jobs import progress as P
from server.jobs.progress import JobArgs
from server.settings import DataDir

KIND = "dataset_build"
EXPORT_KIND = "dataset_export"


class Cancelled(Exception):
    """SIGTERM arrived during the job."""


def _build(job: JobArgs, paths: DataDir, catalog: Catalog, progress: Callable[[int, int], None]) -> None:
    lib = Library(paths, catalog)
    try:
        row = build_dataset(lib, BuildConfig.from_dict(job.args), progress)
        P.emit({"type": "end", "dataset_id": row.id, "hash": row.hash, "frames": row.frames})
    finally:
        lib.close()


def _export(job: JobArgs, paths: DataDir, catalog: Catalog, progress: Callable[[int, int], None]) -> None:
    from server.catalog import datasets as D
    from server.datasets.exports import export_dataset, export_folder
    from server.datasets.files import partial_folder

    fmt, dataset_id = str(job.args["format"]), str(job.args["dataset_id"])
    row = D.get(catalog, dataset_id)
    if row is None:
        raise FileNotFoundError(f"no dataset {dataset_id!r}")
    out = export_folder(paths, row.id, fmt)
    if out.exists():  # exported meanwhile (another request's job)
        P.emit({"type": "end", "format": fmt, "path": str(out), "frames": row.frames, "existing": True})
        return
    try:
        res = export_dataset(fmt, paths.root / row.path, out, progress)
    except Cancelled:
        shutil.rmtree(partial_folder(out), ignore_errors=True)
        raise
    P.emit({"type": "end", **res})


def main(argv: list[str] | None = None) -> int:
    job = P.parse_job_args("python -m server.datasets.worker", [KIND, EXPORT_KIND], argv)
    paths = DataDir(job.data_dir).ensure()
    catalog = Catalog(paths.catalog)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    last = [0.0]
    record = {"type": "build"} if job.kind == KIND else {"type": "export", "format": job.args.get("format"),
                                                          "unit": "images" if job.args.get("format") == "lerobot" else "frames"}

    def progress(done: int, total: int) -> None:
        if stop.is_set():
            raise Cancelled()
        now = time.monotonic()
        if now - last[0] > 0.2 or done == total:
            P.emit({**record, "done": done, "total": total})
            last[0] = now

    try:
        (_build if job.kind == KIND else _export)(job, paths, catalog, progress)
        return P.EXIT_DONE
    except Cancelled:
        return P.EXIT_CANCELLED
    finally:
        catalog.close()


if __name__ == "__main__":
    sys.exit(main())
