"""How much a folder holds on disk: the one walk that dataset deletion and ``steerlab check`` share."""

from __future__ import annotations

import os
from pathlib import Path


def tree_size(folder: Path) -> tuple[int, int]:
    """(bytes, files) of the regular files under ``folder``, links not followed; a file that
    vanishes during the walk is skipped, and a missing folder holds nothing."""
    total = files = 0
    for base, _dirs, names in os.walk(folder):
        for name in names:
            try:
                total += os.lstat(os.path.join(base, name)).st_size
            except OSError:
                continue
            files += 1
    return total, files
