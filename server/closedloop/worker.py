"""The job process for DAgger: ``python -m server.closedloop.worker dagger --data-dir D --job-id N --args JSON``.

``args`` are :class:`server.closedloop.dagger.DaggerConfig` fields (``from_run`` required).
Progress goes to stdout as ``@progress`` lines (see server.jobs.progress); SIGTERM stops the
chain after the current step (training stops at its next step) with exit status 3.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

from server.jobs import progress as P

KIND = "dagger"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m server.closedloop.worker")
    ap.add_argument("kind", choices=[KIND])
    ap.add_argument("--data-dir", required=True)
    ap.add_argument("--job-id", type=int, default=0)
    ap.add_argument("--args", default="{}")
    ns = ap.parse_args(argv)
    from server.closedloop.dagger import DaggerConfig, run_dagger

    cfg = DaggerConfig(**json.loads(ns.args))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        state = run_dagger(cfg, Path(ns.data_dir), progress=P.emit, should_stop=stop.is_set)
    except Exception:
        if stop.is_set():  # cancelled mid-step: the queue's SIGTERM also ended the episode processes
            return P.EXIT_CANCELLED
        raise
    P.emit({"type": "done", "dagger": state["id"], "status": state["status"]})
    return P.EXIT_CANCELLED if state["status"] == "stopped" else P.EXIT_DONE


if __name__ == "__main__":
    sys.exit(main())
