"""Turn SIGTERM and SIGINT into a clean stop, so that a recording is closed, not cut off.

Signal handlers only set an event; the main thread sees it and calls
:meth:`RecordingManager.close`. (Closing from inside a handler could run in the middle of a
catalog write on the same thread.)
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Any, Iterator

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def stop_on_signals(stop: threading.Event, signals: tuple[int, ...] = STOP_SIGNALS) -> Iterator[threading.Event]:
    """Within the block, the given signals set ``stop`` instead of killing the process.

    Must be entered on the main thread (Python only runs signal handlers there); the previous
    handlers are restored on exit.
    """
    received: list[int] = []

    def handler(signum: int, _frame: Any) -> None:
        received.append(signum)
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in signals}
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
