"""Train/val/test splits (60/20/20, seeded) and per-channel normalization statistics.

Two modes:

- ``random``: the paper's split, a seeded permutation of all frames. Neighbouring frames of a
  30 fps recording are nearly identical, so this leaks between splits.
- ``block``: every session is cut into contiguous blocks of about ``block_s`` seconds; the
  blocks (of all sessions) are shuffled with the seed and dealt out one by one, each to the
  split furthest below its 60/20/20 share of the frames. Neighbouring frames then share a
  split, except at the block boundaries. (With only a few blocks the shares can only be
  approximate: use shorter blocks for short recordings.)

Both return sorted int64 row indices, each row in exactly one split.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

MODES = ("random", "block")
FRACTIONS = (0.6, 0.2, 0.2)
NAMES = ("train", "val", "test")


class SplitError(ValueError):
    """A split that cannot be made (unknown mode, bad block length, too few frames)."""


def _counts(n: int) -> tuple[int, int, int]:
    n_train = round(FRACTIONS[0] * n)
    n_val = round(FRACTIONS[1] * n)
    n_val = min(n_val, n - n_train)
    return n_train, n_val, n - n_train - n_val


def random_split(n: int, seed: int) -> dict[str, np.ndarray]:
    """The paper's split: a seeded permutation of the n rows, cut 60/20/20."""
    perm = np.random.default_rng(seed).permutation(n)
    a, b, _ = _counts(n)
    parts = (perm[:a], perm[a : a + b], perm[a + b :])
    return {k: np.sort(p).astype(np.int64) for k, p in zip(NAMES, parts)}


def blocks(session_of_row: np.ndarray, capture_ns: np.ndarray, block_s: float) -> list[np.ndarray]:
    """Contiguous runs of rows of one session spanning at most ``block_s`` seconds each.

    Rows must be grouped by session and in capture order within a session (as the build
    writes them). A new block starts at a session change or when ``block_s`` has elapsed.
    """
    if not block_s > 0:
        raise SplitError(f"block length must be positive, got {block_s}")
    sess = np.asarray(session_of_row)
    t = np.asarray(capture_ns, np.int64)
    out: list[np.ndarray] = []
    start = 0
    span = int(block_s * 1e9)
    for i in range(1, len(t) + 1):
        if i == len(t) or sess[i] != sess[start] or t[i] - t[start] >= span:
            out.append(np.arange(start, i, dtype=np.int64))
            start = i
    return out


def block_split(session_of_row: np.ndarray, capture_ns: np.ndarray, seed: int, block_s: float = 3.0) -> dict[str, np.ndarray]:
    """Seeded block split (see the module docstring)."""
    bl = blocks(session_of_row, capture_ns, block_s)
    n = sum(len(b) for b in bl)
    order = np.random.default_rng(seed).permutation(len(bl))
    targets = dict(zip(NAMES, _counts(n)))
    have = {k: 0 for k in NAMES}
    parts: dict[str, list[np.ndarray]] = {k: [] for k in NAMES}
    for k in order:
        # each block goes to the split furthest below its share (ties: train, val, test)
        name = max(NAMES, key=lambda s: (targets[s] - have[s], -NAMES.index(s)))
        parts[name].append(bl[k])
        have[name] += len(bl[k])
    return {k: np.sort(np.concatenate(v)).astype(np.int64) if v else np.zeros(0, np.int64) for k, v in parts.items()}


def make_split(mode: str, session_of_row: np.ndarray, capture_ns: np.ndarray, seed: int, block_s: float = 3.0) -> dict[str, np.ndarray]:
    n = len(capture_ns)
    if mode not in MODES:
        raise SplitError(f"unknown split mode {mode!r}; use one of {list(MODES)}")
    if n < 3:
        raise SplitError(f"{n} frames are too few for a train/val/test split (need at least 3)")
    return random_split(n, seed) if mode == "random" else block_split(session_of_row, capture_ns, seed, block_s)


DEPTH_EXACT_PX = (1 << 53) // (65535 * 65535)
"""Depth pixels summed per float64 call: their sum of squares stays below 2**53, so it is exact."""


class StatsAccumulator:
    """Exact per-channel sums over uint8 color and uint16 depth, in any order (integer arithmetic).

    Each call adds images; the result does not depend on how rows are grouped, so workers may add
    them in any order and the statistics stay bit-for-bit reproducible. Color keeps a histogram
    per channel (float32 counts from ``cv2.calcHist``, exact below 2**24 per call); depth keeps
    the sum and the sum of squares as Python ints, each part summed in float64 by OpenCV, exact
    because every partial sum is an integer below 2**53 (see :data:`DEPTH_EXACT_PX`).
    """

    def __init__(self) -> None:
        self.n_px = 0
        self.rgb_hist = np.zeros((3, 256), np.int64)
        self.d_sum = 0
        self.d_sq = 0

    def add(self, color: np.ndarray, depth: np.ndarray) -> StatsAccumulator:
        """Add color (..., H, W, 3) uint8 and depth (..., H, W) uint16 images."""
        self.add_color(color)
        self.add_depth(depth)
        return self

    def add_color(self, color: np.ndarray) -> None:
        """Add color images (..., H, W, 3) uint8 to the per-channel histograms."""
        import cv2  # calcHist releases the GIL

        w = color.shape[-2]
        img = np.ascontiguousarray(color).reshape(-1, w, 3)
        step = max(1, (1 << 23) // w)  # image rows per call: keeps every bin count exact in float32
        for lo in range(0, img.shape[0], step):
            part = img[lo : lo + step]
            for ch in range(3):
                self.rgb_hist[ch] += cv2.calcHist([part], [ch], None, [256], [0, 256]).astype(np.int64).ravel()

    def add_depth(self, depth: np.ndarray) -> None:
        """Add depth images (..., H, W) uint16 to the sum and sum of squares (exact, see the class)."""
        import cv2  # sumElems and norm release the GIL; both sum float64 in SIMD, far cheaper than a histogram

        w = depth.shape[-1]
        dimg = np.ascontiguousarray(depth).reshape(-1, w)
        step = max(1, DEPTH_EXACT_PX // w)
        for lo in range(0, dimg.shape[0], step):
            part = dimg[lo : lo + step].astype(np.float64)
            self.d_sum += int(cv2.sumElems(part)[0])
            self.d_sq += int(cv2.norm(part, cv2.NORM_L2SQR))
        self.n_px += int(dimg.size)

    def merge(self, other: StatsAccumulator) -> None:
        self.n_px += other.n_px
        self.rgb_hist += other.rgb_hist
        self.d_sum += other.d_sum
        self.d_sq += other.d_sq

    def result(self) -> dict[str, object]:
        """{"rgb_mean":[3], "rgb_std":[3], "depth_mean", "depth_std"} in raw units (0..255, mm).

        Depth statistics include invalid (0) pixels, since the network sees them too.
        """
        if self.n_px == 0:
            raise SplitError("the training split is empty: no statistics")
        v = np.arange(256, dtype=np.float64)
        n = self.rgb_hist.sum(axis=1).astype(np.float64)
        mean = (self.rgb_hist * v).sum(axis=1) / n
        var = (self.rgb_hist * v * v).sum(axis=1) / n - mean**2
        d_mean = self.d_sum / self.n_px
        d_var = self.d_sq / self.n_px - d_mean**2
        return {
            "rgb_mean": [float(x) for x in mean],
            "rgb_std": [float(max(np.sqrt(max(x, 0.0)), 1e-6)) for x in var],
            "depth_mean": float(d_mean),
            "depth_std": float(max(np.sqrt(max(d_var, 0.0)), 1e-6)),
            "pixels": int(self.n_px),
            "depth_includes_invalid": True,
        }


def label_distribution(labels: np.ndarray, splits: dict[str, np.ndarray]) -> dict[str, dict[str, int]]:
    from server.curate.labels import histogram

    return {k: histogram(np.asarray(labels)[v]) for k, v in splits.items()}


def split_of_rows(n: int, splits: dict[str, np.ndarray]) -> np.ndarray:
    """(n,) int8: 0 train, 1 val, 2 test (for a quick look at how blocks were dealt)."""
    out = np.full(n, -1, np.int8)
    for code, name in enumerate(NAMES):
        out[splits[name]] = code
    return out


def check_partition(n: int, splits: dict[str, np.ndarray]) -> None:
    """Raise SplitError unless every row 0..n-1 is in exactly one split."""
    allrows = np.concatenate([splits[k] for k in NAMES]) if n else np.zeros(0, np.int64)
    if len(allrows) != n or not np.array_equal(np.sort(allrows), np.arange(n)):
        raise SplitError("splits are not a partition of the rows")


__all__: Sequence[str] = ("MODES", "StatsAccumulator", "block_split", "blocks", "make_split", "random_split")
