"""Recompute a built dataset's content hash from its files, to tell whether it is still the
dataset its card names.

The builder hashes the colour, then the depth bytes of each block of
:data:`server.datasets.build.BLOCK_ROWS` rows as it writes them, then the labels and the splits
(:func:`server.datasets.build.content_hash`). This reads ``color.npy``, ``depth.npy``,
``labels.npy`` and ``splits.npz`` back in the same order, so a flipped bit, a truncated file or
a file swapped for another dataset's gives another hash. It reads every byte once (about
300 MB/s on a 2-core VM): a check to run now and then, not at every start.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from server.datasets.build import BLOCK_ROWS, HASH_NAME, content_hash


@dataclass(frozen=True)
class HashCheck:
    """The hash the card records and the one the files give (None when they cannot be read)."""

    recorded: str
    computed: str | None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.computed is not None and self.computed == self.recorded


def compute_hash(folder: Path, progress: Callable[[int, int], None] | None = None) -> str:
    """The content hash of the dataset in ``folder``; ``progress(rows_done, rows)`` per block.
    Raises OSError or ValueError when a file is missing, truncated or not the arrays expected."""
    color = np.load(folder / "color.npy", mmap_mode="r")
    depth = np.load(folder / "depth.npy", mmap_mode="r")
    labels = np.load(folder / "labels.npy")
    with np.load(folder / "splits.npz") as z:
        splits = {k: np.asarray(z[k]) for k in ("train", "val", "test")}
    n = len(labels)
    if color.ndim != 4 or depth.ndim != 3 or len(color) != n or len(depth) != n:
        raise ValueError(f"arrays disagree: color {color.shape}, depth {depth.shape}, labels {labels.shape}")
    digests = []
    for lo in range(0, n, BLOCK_ROWS):
        hi = min(n, lo + BLOCK_ROWS)
        h = hashlib.new(HASH_NAME)
        h.update(np.ascontiguousarray(color[lo:hi]).data.cast("B"))
        h.update(np.ascontiguousarray(depth[lo:hi], "<u2").data.cast("B"))
        digests.append(h.digest())
        if progress is not None:
            progress(hi, n)
    return content_hash(digests, labels, splits, n, int(color.shape[1]))


def verify_dataset(folder: Path, recorded: str, progress: Callable[[int, int], None] | None = None) -> HashCheck:
    """Compare the hash of the files in ``folder`` with ``recorded`` (the catalog's and card's)."""
    try:
        return HashCheck(recorded, compute_hash(folder, progress))
    except (OSError, ValueError, KeyError) as exc:
        return HashCheck(recorded, None, f"{type(exc).__name__}: {exc}")
