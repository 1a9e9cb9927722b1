"""The job process of a closed-loop evaluation: ``python -m server.closedloop.worker closedloop --data-dir D --job-id N --args JSON``.

``args``: ``run_ids`` (runs with an exported model), ``episodes``, ``seconds`` and optionally
``worlds``, ``seed0`` and ``rate_hz``, or ``suite`` (``standard`` | ``quick``, which overrides
those); optionally ``backend`` (the learned drivers' runtime, default ``onnx``), ``expert``
(default true: the expert drives the same episodes), ``workers`` (episode processes) and
``record`` (default true: episodes become sessions) and ``expert_views`` (extra reference
experts that see only that view, e.g. ``["camera-memory"]``).
Everything goes to :func:`out_dir` (``<data>/closedloop/job-<N>/``): progress.jsonl while it runs, summary.json and report.html at the end (see
:func:`server.closedloop.runner.run_closed_loop`). Progress goes to stdout as ``@progress``
lines: the runner's ``start``, ``episode`` (with ``done`` and ``total``) and ``end`` events.
SIGTERM stops it between two simulation steps; the progress file is closed and it exits with status 3.
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path
from types import FrameType
from typing import Any

from server.jobs import progress as P

KIND = "closedloop"


def out_dir(data_dir: Path, job_id: int) -> Path:
    """Where closed-loop job ``job_id`` writes its files."""
    return Path(data_dir) / "closedloop" / f"job-{int(job_id)}"


class Cancelled(Exception):
    """SIGTERM arrived during the evaluation."""


def _cancel(signum: int, frame: FrameType | None) -> None:
    raise Cancelled()


def main(argv: list[str] | None = None) -> int:
    job = P.parse_job_args("python -m server.closedloop.worker", [KIND], argv)
    signal.signal(signal.SIGTERM, _cancel)
    from server.closedloop.runner import default_workers, run_closed_loop

    a: dict[str, Any] = job.args
    optional = {key: a[key] for key in ("seed0", "rate_hz", "backend", "expert") if a.get(key) is not None}
    try:
        run_closed_loop(list(a["run_ids"]), int(a.get("episodes", 5)), float(a.get("seconds", 60.0)), data_dir=job.data_dir,
                        worlds=a.get("worlds") or None, out=out_dir(job.data_dir, job.job_id), progress=P.emit,
                        suite=a.get("suite") or None, workers=int(a.get("workers") or default_workers()),
                        record=bool(a.get("record", True)), expert_views=tuple(a.get("expert_views") or ()), **optional)
    except Cancelled:
        return P.EXIT_CANCELLED
    return P.EXIT_DONE


if __name__ == "__main__":
    sys.exit(main())
