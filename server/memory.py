"""Keep the server's resident memory flat over days of recording (glibc's allocator).

The server moves ~4 MB/s of frames through many threads: Zenoh's receive threads build each
frameset, the recorder's thread writes and frees it, the event loop's worker threads colorize
depth for viewers. glibc gives each thread its own malloc arena, and a buffer allocated in one
and freed in another leaves arenas fragmented: the memory is free but stays resident. The soak
(``bench/soak.py``) showed the server growing 5 to 10 MB per recording and with no end in sight.

Two standard glibc knobs fix it, applied by :func:`tune_allocator` when the server starts:

- ``M_ARENA_MAX``: at most a few arenas, so frees land in an arena that is reused soon;
- ``malloc_trim(0)`` from a :class:`Trimmer` thread every ``period_s`` (30 s): free pages
  inside every arena go back to the kernel.

Neither changes what the program does; on a C library without them (musl, macOS) both are
no-ops. ``STEERLAB_MALLOC_ARENA_MAX=0`` leaves glibc's default.

**Python's cycle collector** is the other memory pause. A full (generation 2) collection walks
every tracked object, ~83,000 in `steerlab serve` once it is up (FastAPI, pydantic, NumPy, Zenoh),
and holds the GIL meanwhile: 70 ms of CPU on the event loop, measured while an attack opened
1,100 connections, whose allocations bring full collections on sooner. The operator's
commands wait for it like for anything else on the loop. :func:`freeze_startup_heap` (called
once the server is up) moves the objects that exist then, which live as long as the server,
out of the collector's sight (``gc.freeze``); later collections walk only what came after.
A process that ends with the server (``steerlab serve``) leaves them frozen, which also
spares it a last full collection on the way out (a second of the shutdown on a loaded
machine); :func:`unfreeze_heap` hands them back where the process goes on after a server
(``BackgroundServer.stop``: the tests start many), so the cycles of stopped servers are still
collected.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc
import logging
import threading
from typing import Any

log = logging.getLogger(__name__)

M_ARENA_MAX = -8  # from glibc's <malloc.h>
DEFAULT_ARENA_MAX = 2
TRIM_PERIOD_S = 30.0


@functools.cache
def glibc() -> Any | None:
    """The process's C library if it is glibc (it has ``malloc_trim`` and ``mallopt``), else None."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    if not (hasattr(libc, "malloc_trim") and hasattr(libc, "mallopt") and hasattr(libc, "gnu_get_libc_version")):
        return None
    return libc


def tune_allocator(arena_max: int = DEFAULT_ARENA_MAX) -> bool:
    """Cap glibc's malloc arenas at ``arena_max`` (0: leave the default); True if applied.

    Arenas already made keep existing, so call it before the server starts its threads.
    """
    libc = glibc()
    if libc is None or arena_max <= 0:
        return False
    ok = bool(libc.mallopt(M_ARENA_MAX, int(arena_max)))
    log.debug("malloc arena max %d: %s", arena_max, "set" if ok else "refused")
    return ok


def trim() -> bool:
    """Give free heap pages back to the kernel (``malloc_trim(0)``); True if any were released."""
    libc = glibc()
    return bool(libc.malloc_trim(0)) if libc is not None else False


class Trimmer:
    """A daemon thread that calls :func:`trim` every ``period_s`` until :meth:`stop`.

    A trim walks the arenas under their locks for about a millisecond, which threads that
    allocate meanwhile wait out; twice a minute costs nothing measurable.
    """

    def __init__(self, period_s: float = TRIM_PERIOD_S) -> None:
        self.period_s = period_s
        self.trims = 0
        self.trimmed = threading.Event()  # set after each trim (for whoever wants to wait on one)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="malloc-trim", daemon=True)

    def start(self) -> "Trimmer":
        if glibc() is not None:
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            trim()
            self.trims += 1
            self.trimmed.set()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5)


def freeze_startup_heap() -> int:
    """Collect once, then keep every object alive now out of later collections (``gc.freeze``);
    returns how many objects were frozen."""
    gc.collect()
    gc.freeze()
    frozen = gc.get_freeze_count()
    log.debug("%d objects frozen out of the cycle collector", frozen)
    return frozen


def unfreeze_heap() -> None:
    """Undo :func:`freeze_startup_heap`: frozen objects are collected again when unreachable."""
    gc.unfreeze()
