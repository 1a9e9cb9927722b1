"""The job process for DAgger: ``python -m server.dagger.worker dagger --data-dir D --job-id N --args JSON``.

``args`` are :class:`server.dagger.loop.DaggerConfig` fields (``from_run`` required; the
queue's job carries its ``dagger_id``, so a requeued job resumes its chain). Progress goes to
stdout as ``@progress`` lines (see server.jobs.progress); SIGTERM stops the chain after the
current step (training stops at its next step) with exit status 3.
"""

from __future__ import annotations

import signal
import sys
import threading

from server.jobs import progress as P

KIND = "dagger"


def main(argv: list[str] | None = None) -> int:
    job = P.parse_job_args("python -m server.dagger.worker", [KIND], argv)
    from server.dagger.loop import DaggerConfig, run_dagger

    cfg = DaggerConfig(**job.args)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        state = run_dagger(cfg, job.data_dir, progress=P.emit, should_stop=stop.is_set)
    except Exception:
        if stop.is_set():  # cancelled mid-step: the queue's SIGTERM also ended the episode processes
            return P.EXIT_CANCELLED
        raise
    P.emit({"type": "done", "dagger": state["id"], "status": state["status"]})
    return P.EXIT_CANCELLED if state["status"] == "stopped" else P.EXIT_DONE


if __name__ == "__main__":
    sys.exit(main())
