"""A little disk space held back, so a recording can still be closed when the disk fills up.

When the disk fills mid-recording, the file is finished in place (cut after its last whole
record, closed with a ``recovered`` event and a footer, see :mod:`server.recording.recover`).
That needs a few hundred bytes, and cutting the partial chunk usually frees them; but when the
disk filled exactly at a chunk boundary there is nothing to cut, and the footer itself fails
with ``ENOSPC``. So the recorder keeps a file of :data:`RESERVE_BYTES` of real blocks in the
recordings folder, deletes it to make room when a recovery hits a full disk, and makes it again
at the next start when there is room.
"""

from __future__ import annotations

import errno
import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)

RESERVE_NAME = ".steerlab-reserve"
RESERVE_BYTES = 512 * 1024
FULL_DISK = (errno.ENOSPC, errno.EDQUOT)


class SpaceReserve:
    """The reserve file in ``folder``; :meth:`ensure` makes it, :meth:`release` frees it."""

    def __init__(self, folder: Path, size: int = RESERVE_BYTES) -> None:
        self.path = Path(folder) / RESERVE_NAME
        self.size = size

    @property
    def held(self) -> bool:
        try:
            return self.path.stat().st_size >= self.size
        except OSError:
            return False

    def ensure(self) -> bool:
        """Hold the reserve (allocating real blocks, not a sparse file); False if there is no room."""
        if self.held:
            return True
        # A name of this process's own: recorders in several processes (parallel closed-loop
        # episodes) may make the reserve at the same moment; the rename is atomic either way.
        tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                try:
                    os.posix_fallocate(fd, 0, self.size)
                except OSError as exc:
                    if exc.errno in FULL_DISK:
                        raise
                    os.write(fd, b"\0" * self.size)  # a filesystem without fallocate
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, self.path)
            return True
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            if exc.errno in FULL_DISK:
                log.warning("no room for the %d-byte disk reserve in %s", self.size, self.path.parent)
                return False
            raise

    def release(self) -> bool:
        """Delete the reserve to make room; True if it was there."""
        try:
            self.path.unlink()
        except FileNotFoundError:
            return False
        log.warning("disk full: released the %d-byte reserve in %s to close a recording", self.size, self.path.parent)
        return True
