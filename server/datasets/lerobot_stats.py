"""Feature statistics in LeRobot's form: min, max, mean, std, count and quantiles q01..q99.

LeRobot keeps per-feature statistics in ``meta/stats.json`` and per episode in the episodes
table (``stats/<feature>/<stat>`` columns); its quantile normalization reads ``q01``..``q99``.
Image statistics are per channel, shaped ``(C, 1, 1)``; vectors and scalars per element.
"""

from __future__ import annotations

from typing import Any

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)


def vector_stats(x: np.ndarray) -> dict[str, Any]:
    """Statistics of an (N,) or (N, D) array, per element of D (an (N,) array counts as D = 1)."""
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    q = np.quantile(x, QUANTILES, axis=0) if len(x) else np.zeros((len(QUANTILES), x.shape[1]))
    out: dict[str, Any] = {
        "min": x.min(axis=0).tolist(), "max": x.max(axis=0).tolist(),
        "mean": x.mean(axis=0).tolist(), "std": x.std(axis=0).tolist(), "count": [len(x)],
    }  # fmt: skip
    out.update({k: q[i].tolist() for i, k in enumerate(QUANTILE_KEYS)})
    return out


def image_stats(images: np.ndarray, scale: float) -> dict[str, Any]:
    """Per-channel statistics of (N, H, W, C) images divided by ``scale``, as (C, 1, 1) lists."""
    x = np.asarray(images, np.float64) / scale
    flat = x.reshape(-1, x.shape[-1])
    s = vector_stats(flat)
    return {k: ([len(x)] if k == "count" else [[[float(v)]] for v in s[k]]) for k in STAT_KEYS}


def flatten(stats: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """``{"action": {"mean": [..]}}`` -> ``{"stats/action/mean": [..]}`` (episode-table columns)."""
    return {f"stats/{feat}/{k}": v for feat, s in stats.items() for k, v in s.items()}
