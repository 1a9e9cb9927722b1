"""Making renames and new files durable: fsync of a directory entry (and of the files in it).

Every "write to a temporary name, then rename" in steerlab (dataset builds and deletions,
recording recovery) is only crash-safe once the directory holding the new name is synced too;
this is the one implementation of that step.
"""

from __future__ import annotations

import os
from pathlib import Path


def fsync_dir(path: Path, files: bool = False) -> None:
    """fsync the directory ``path`` itself, so a rename or a new entry in it survives a crash; with
    ``files``, first every regular file directly in it."""
    for p in path.iterdir() if files else []:
        if p.is_file():
            with open(p, "rb") as f:
                os.fsync(f.fileno())
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
