"""The job process of a dataset build: ``python -m server.datasets.worker dataset_build --data-dir D --job-id N --args JSON``.

``args`` is a :class:`~server.datasets.build.BuildConfig` as a dict. Progress goes to stdout as
``@progress`` lines (see :mod:`server.jobs.progress`): ``{"type": "build", "done", "total"}``,
then ``{"type": "end", "dataset_id", "hash", "frames"}``. SIGTERM cancels the build at the next
block (its temporary folder is removed) and exits with status 3.
"""

from __future__ import annotations

import signal
import sys
import threading
import time

from server.catalog import Catalog
from server.curate.library import Library
from server.datasets.build import BuildConfig, build_dataset
from server.jobs import progress as P
from server.settings import DataDir

KIND = "dataset_build"


class Cancelled(Exception):
    """SIGTERM arrived during the build."""


def main(argv: list[str] | None = None) -> int:
    job = P.parse_job_args("python -m server.datasets.worker", [KIND], argv)
    cfg = BuildConfig.from_dict(job.args)
    paths = DataDir(job.data_dir).ensure()
    catalog = Catalog(paths.catalog)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    last = [0.0]

    def progress(done: int, total: int) -> None:
        if stop.is_set():
            raise Cancelled()
        now = time.monotonic()
        if now - last[0] > 0.2 or done == total:
            P.emit({"type": "build", "done": done, "total": total})
            last[0] = now

    lib = Library(paths, catalog)
    try:
        row = build_dataset(lib, cfg, progress)
        P.emit({"type": "end", "dataset_id": row.id, "hash": row.hash, "frames": row.frames})
        return P.EXIT_DONE
    except Cancelled:
        return P.EXIT_CANCELLED
    finally:
        lib.close()
        catalog.close()


if __name__ == "__main__":
    sys.exit(main())
