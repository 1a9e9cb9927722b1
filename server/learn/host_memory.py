"""Keeping freed host memory in the process during CPU training, so that big tensors are not re-faulted every step.

glibc's malloc serves large blocks (above a threshold of at most 32 MB) with ``mmap`` and hands
them back to the kernel on ``free``. A training step allocates fresh weight gradients (NetConEmb's
first FC layer alone: 2,880 x 28,800 fp32 = 332 MB) and activations every step, so every step the
kernel maps and zero-fills the same pages again: the weight-gradient GEMM of that layer ran about
three times slower into fresh memory than into memory already touched (bench/bench_train.py).

:func:`reuse_freed_memory` turns ``mmap`` off for malloc and raises the trim threshold, so freed
blocks stay in the heap and the next step reuses them; on exit it restores glibc's defaults and
returns the free heap to the kernel. Numbers are unaffected (only where tensors live changes).
Where the C library is not glibc (macOS, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
from contextlib import contextmanager
from typing import Iterator

from server.memory import glibc

# mallopt parameters (glibc malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_DEFAULT_TRIM_THRESHOLD = 128 * 1024
_DEFAULT_MMAP_MAX = 65536
_KEEP_TRIM_THRESHOLD = 2**31 - 1  # the largest value mallopt takes (an int)
_depth = 0  # open reuse_freed_memory contexts; the outermost one restores the defaults


def keep_freed_memory(libc: ctypes.CDLL) -> bool:
    """Make malloc keep freed blocks (no mmap, no trimming); True if glibc accepted both settings."""
    return bool(libc.mallopt(_M_MMAP_MAX, 0)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, _KEEP_TRIM_THRESHOLD))


def release_freed_memory(libc: ctypes.CDLL) -> None:
    """Restore glibc's defaults for mmap and trimming and give the free heap back to the kernel."""
    libc.mallopt(_M_MMAP_MAX, _DEFAULT_MMAP_MAX)
    libc.mallopt(_M_TRIM_THRESHOLD, _DEFAULT_TRIM_THRESHOLD)
    libc.malloc_trim(0)


@contextmanager
def reuse_freed_memory(enabled: bool = True) -> Iterator[bool]:
    """Inside, freed host memory stays in the process for reuse; yields whether that is in effect.

    The settings are process-wide: nested contexts share them and the outermost exit restores them.
    """
    global _depth
    libc = glibc() if enabled else None
    if libc is None:
        yield False
        return
    _depth += 1
    try:
        yield keep_freed_memory(libc)
    finally:
        _depth -= 1
        if _depth == 0:
            release_freed_memory(libc)
