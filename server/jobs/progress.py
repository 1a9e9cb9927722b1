"""The tiny protocol between a job process and the queue that runs it.

A job reports progress by printing one line ``@progress {json}`` to stdout; everything else it
prints goes to the job's log. Its exit status says how it ended: 0 done, 3 cancelled (after a
SIGTERM it stopped cleanly, e.g. with a resumable checkpoint), anything else failed.
"""

from __future__ import annotations

import json
import sys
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
