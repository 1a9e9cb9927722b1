"""The tiny protocol between a job process and the queue that runs it.

A job reports progress by printing one line ``@progress {json}`` to stdout; everything else it
prints goes to the job's log. Its exit status says how it ended: 0 done, 3 cancelled (after a
SIGTERM it stopped cleanly, e.g. with a resumable checkpoint), anything else failed. Its
command line is :func:`parse_job_args`'s.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

PREFIX = "@progress "
EXIT_DONE = 0
EXIT_CANCELLED = 3


def emit(progress: dict[str, Any]) -> None:
    """Called inside a job process: send one progress record to the queue."""
    sys.stdout.write(PREFIX + json.dumps(progress, separators=(",", ":")) + "\n")
    sys.stdout.flush()


def parse(line: str) -> dict[str, Any] | None:
    """The progress record of a stdout line, or None if the line is ordinary output."""
    if not line.startswith(PREFIX):
        return None
    try:
        value = json.loads(line[len(PREFIX):])
    except json.JSONDecodeError:
        return None
    return value if isinstance(value, dict) else None


@dataclass(frozen=True)
class JobArgs:
    """What the queue passes a job process on its command line."""

    kind: str
    data_dir: Path
    job_id: int
    args: dict[str, Any]


def parse_job_args(prog: str, kinds: list[str], argv: list[str] | None = None) -> JobArgs:
    """Parse ``KIND --data-dir D --job-id N --args JSON``, the command line every job process gets."""
    ap = argparse.ArgumentParser(prog=prog)
    ap.add_argument("kind", choices=kinds)
    ap.add_argument("--data-dir", required=True)
    ap.add_argument("--job-id", type=int, default=0)
    ap.add_argument("--args", default="{}")
    ns = ap.parse_args(argv)
    args = json.loads(ns.args)
    if not isinstance(args, dict):
        ap.error("--args must be a JSON object")
    return JobArgs(ns.kind, Path(ns.data_dir), ns.job_id, args)
