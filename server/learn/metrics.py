"""Regression metrics of the paper's Table 2 and the per-level analyses, in plain numpy, and
how a metrics.json lays them out (its scoring version, its ablation blocks).

No torch here: reports, figures and the web process may import this module.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from robot_agent.safety import STEERING_LEVELS

LEVELS: tuple[float, ...] = STEERING_LEVELS  # the expert's steering levels, rad/s

SCORED_ON_DIR = "scored_on"
"""A run's folder for its scores on other datasets (``steerlab eval RUN --on DATASET``), one
``<dataset id>.json`` each; reports read them."""


def _pair(y_true: np.ndarray, y_pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(y_true, dtype=np.float64).ravel()
    p = np.asarray(y_pred, dtype=np.float64).ravel()
    if t.shape != p.shape or t.size == 0:
        raise ValueError(f"need two non-empty arrays of equal length, got {t.shape} and {p.shape}")
    return t, p


def mae(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Mean absolute error."""
    t, p = _pair(y_true, y_pred)
    return float(np.mean(np.abs(t - p)))


def rmse(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Root mean squared error."""
    t, p = _pair(y_true, y_pred)
    return float(np.sqrt(np.mean((t - p) ** 2)))


def medae(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Median absolute error."""
    t, p = _pair(y_true, y_pred)
    return float(np.median(np.abs(t - p)))


def r2(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Coefficient of determination R^2 = 1 - sum((y - y_hat)^2) / sum((y - mean(y))^2).

    This is the paper's "variance score" (VS), scikit-learn's ``r2_score``. Unlike explained
    variance it counts a constant bias as error, so a prediction offset by a constant scores
    below 1 (and below 0 if the offset is large). A constant target: 1.0 if predicted exactly,
    else 0.0 (scikit-learn's convention).
    """
    t, p = _pair(y_true, y_pred)
    ss_res = float(np.sum((t - p) ** 2))
    ss_tot = float(np.sum((t - np.mean(t)) ** 2))
    if ss_tot == 0.0:
        return 1.0 if ss_res == 0.0 else 0.0
    return 1.0 - ss_res / ss_tot


def explained_variance(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Explained variance 1 - Var(y - y_hat) / Var(y) (scikit-learn's ``explained_variance_score``).

    Blind to a constant bias (the residuals' mean is removed); reported next to R^2, never as VS.
    A constant target: 1.0 if the residuals are constant too, else 0.0 (scikit-learn's convention).
    """
    t, p = _pair(y_true, y_pred)
    var_t = float(np.var(t))
    var_r = float(np.var(t - p))
    if var_t == 0.0:
        return 1.0 if var_r == 0.0 else 0.0
    return 1.0 - var_r / var_t


# metrics.json's "scoring" version: 2 = VS is R^2 and Tables 2/3 are computed in fp32 unless named.
# Files without it (version 1) called explained variance "variance_score" and were scored under
# autocast; ``steerlab eval RUN`` rescores them.
SCORING_VERSION = 2


def scoring_version(metrics: dict[str, Any]) -> int:
    """The scoring version a metrics.json was written with (1 = before R^2 and fp32)."""
    return int((metrics.get("scoring") or {}).get("version", 1))


def ablation_blocks(metrics: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Table 3's results per zeroing space, ``{"normalized": {"note", "color", "depth"}, "raw": ...}``,
    in the order evaluation computed them. A metrics.json written before raw-space zeroing existed
    has only ``modes`` (zeroed in normalized space) and its ``ablation_note``."""
    if metrics.get("ablation"):
        return dict(metrics["ablation"])
    return {"normalized": {"note": metrics.get("ablation_note", ""), "color": metrics["modes"]["color"],
                           "depth": metrics["modes"]["depth"]}}


# Keys of one row of Table 2/3 in metrics.json: "vs_r2" is VS = R^2; "explained_variance" is its own column.
METRIC_KEYS: tuple[str, ...] = ("mae", "rmse", "medae", "vs_r2", "explained_variance")


def regression_metrics(y_true: np.ndarray, y_pred: np.ndarray) -> dict[str, float]:
    """MAE, RMSE, MedAE (rad/s), VS (= R^2) and explained variance, plus n."""
    t, p = _pair(y_true, y_pred)
    return {"mae": mae(t, p), "rmse": rmse(t, p), "medae": medae(t, p), "vs_r2": r2(t, p),
            "explained_variance": explained_variance(t, p), "n": int(t.size)}


def quantize(values: np.ndarray, levels: tuple[float, ...] = LEVELS) -> np.ndarray:
    """Index of the nearest level for each value (ties go to the lower level)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    lv = np.asarray(levels, dtype=np.float64)
    nearest: np.ndarray = np.argmin(np.abs(v[:, None] - lv[None, :]), axis=1)
    return nearest


def confusion_matrix(y_true: np.ndarray, y_pred: np.ndarray, levels: tuple[float, ...] = LEVELS) -> list[list[int]]:
    """Counts[i][j] = frames whose true level is i and whose prediction rounds to level j."""
    t, p = _pair(y_true, y_pred)
    ti, pi = quantize(t, levels), quantize(p, levels)
    k = len(levels)
    m = np.zeros((k, k), dtype=np.int64)
    np.add.at(m, (ti, pi), 1)
    return m.tolist()


def per_level(y_true: np.ndarray, y_pred: np.ndarray, levels: tuple[float, ...] = LEVELS) -> list[dict[str, float | int | None]]:
    """For each true steering level: count, MAE, RMSE, mean error (bias) and quantized accuracy."""
    t, p = _pair(y_true, y_pred)
    ti, pi = quantize(t, levels), quantize(p, levels)
    rows: list[dict[str, float | int | None]] = []
    for i, level in enumerate(levels):
        sel = ti == i
        n = int(sel.sum())
        if n == 0:
            rows.append({"level": level, "n": 0, "mae": None, "rmse": None, "bias": None, "accuracy": None})
            continue
        err = p[sel] - t[sel]
        rows.append(
            {
                "level": level,
                "n": n,
                "mae": float(np.mean(np.abs(err))),
                "rmse": float(np.sqrt(np.mean(err**2))),
                "bias": float(np.mean(err)),
                "accuracy": float(np.mean(pi[sel] == i)),
            }
        )
    return rows


def quantized_accuracy(y_true: np.ndarray, y_pred: np.ndarray, levels: tuple[float, ...] = LEVELS) -> float:
    """Share of frames whose prediction rounds to the true level."""
    t, p = _pair(y_true, y_pred)
    return float(np.mean(quantize(t, levels) == quantize(p, levels)))


def huber(y_true: np.ndarray, y_pred: np.ndarray, delta: float = 1.0) -> float:
    """Mean Huber loss: 0.5 a^2 for |a| <= delta, else delta (|a| - 0.5 delta)."""
    t, p = _pair(y_true, y_pred)
    a = np.abs(t - p)
    return float(np.mean(np.where(a <= delta, 0.5 * a**2, delta * (a - 0.5 * delta))))
