"""How far each import running in the server has got, for the Sessions page's progress bar.

An import (:func:`server.curate.importer.import_mcap`) runs inside its HTTP request, which answers
only when the new session is written; a large ROS 2 bag takes minutes. The request's thread
reports here as it goes, and ``GET /api/sessions/imports/progress`` reads it, so the page can draw
the phase and the counts while it waits. Nothing here outlives the server: it is a picture of
the imports in flight, not a record.
"""

from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass
from typing import Any

from server.curate.importer import ProgressFn


@dataclass
class ImportState:
    """One import in flight: its source's name under ``imports/``, the phase, counts, start time."""

    path: str
    phase: str = "starting"
    done: int = 0
    total: int = 0
    started: float = 0.0


class ImportProgress:
    """The imports in flight, by source name (thread-safe: requests run in worker threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._active: dict[str, ImportState] = {}

    def begin(self, path: str) -> ProgressFn:
        """Register an import of ``path``; returns the callback to hand to ``import_mcap``."""
        with self._lock:
            self._active[path] = ImportState(path, started=time.time())

        def report(phase: str, done: int, total: int) -> None:
            with self._lock:
                state = self._active.get(path)
                if state is not None:
                    state.phase, state.done, state.total = phase, int(done), int(total)

        return report

    def end(self, path: str) -> None:
        """The import of ``path`` has finished, one way or the other."""
        with self._lock:
            self._active.pop(path, None)

    def snapshot(self) -> list[dict[str, Any]]:
        """Every import in flight, oldest first."""
        with self._lock:
            return [asdict(s) for s in sorted(self._active.values(), key=lambda s: s.started)]
