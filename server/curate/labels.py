"""Labels of frames: the command applied at capture, optionally shifted by a latency.

A frame's label is the angular velocity the agent was applying when it captured the frame
(recorded with the frame, so synchronization is exact). Operators react late, so a latency
shift of ``N`` ms uses instead the command in effect ``N`` ms after the capture: the label of
the last recorded frame captured at or before ``capture + N``. A frame whose shifted time lies
past the end of the recording has no known label and is dropped (and counted).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot_agent.safety import STEERING_LEVELS as LEVELS
from robot_agent.safety import level_key

MAX_SHIFT_MS = 2000.0


def histogram(labels: np.ndarray) -> dict[str, int]:
    """Counts per steering level (every level present, in order)."""
    levels = np.asarray(LEVELS)
    idx = np.abs(np.asarray(labels, np.float64)[:, None] - levels[None, :]).argmin(axis=1) if len(labels) else []
    counts = np.bincount(np.asarray(idx, np.int64), minlength=len(LEVELS))
    return {level_key(lv): int(c) for lv, c in zip(LEVELS, counts)}


@dataclass
class Shifted:
    """Labels after a latency shift, for every frame of a recording."""

    labels: np.ndarray  # float64 (n,)
    valid: np.ndarray  # bool (n,): False where capture + shift is past the last frame
    shift_ms: float


def check_shift(shift_ms: float) -> float:
    shift_ms = float(shift_ms)
    if not np.isfinite(shift_ms) or not 0.0 <= shift_ms <= MAX_SHIFT_MS:
        raise ValueError(f"latency shift {shift_ms} ms must be between 0 and {MAX_SHIFT_MS:g} ms")
    return shift_ms


def shift_labels(capture_ns: np.ndarray, labels: np.ndarray, shift_ms: float) -> Shifted:
    """Labels of the frames when each uses the command ``shift_ms`` after its capture.

    ``capture_ns`` (ascending) and ``labels`` cover every frame of the recording, excluded ones
    included: what the robot applied during an excluded range is still known.
    """
    shift_ms = check_shift(shift_ms)
    t = np.asarray(capture_ns, np.int64)
    lab = np.asarray(labels, np.float64)
    if shift_ms == 0 or len(t) == 0:
        return Shifted(lab.copy(), np.ones(len(t), bool), shift_ms)
    target = t + round(shift_ms * 1e6)
    j = np.searchsorted(t, target, side="right") - 1
    valid = target <= t[-1]
    return Shifted(lab[np.clip(j, 0, len(t) - 1)], valid, shift_ms)


def shift_effect(capture_ns: np.ndarray, labels: np.ndarray, keep: np.ndarray, shift_ms: float) -> dict[str, object]:
    """The label distribution of the kept frames before and after a shift (for the API and UI)."""
    keep = np.asarray(keep, bool)
    s = shift_labels(capture_ns, labels, shift_ms)
    used = keep & s.valid
    before = np.asarray(labels, np.float64)[keep]
    after = s.labels[used]
    changed = int((np.abs(s.labels - np.asarray(labels, np.float64)) > 1e-9)[used].sum())
    return {
        "shift_ms": s.shift_ms,
        "before": histogram(before),
        "after": histogram(after),
        "frames_before": int(keep.sum()),
        "frames_after": int(used.sum()),
        "dropped": int((keep & ~s.valid).sum()),
        "changed": changed,
    }


def response_lag(capture_ns: np.ndarray, applied: np.ndarray, expert: np.ndarray, max_lag: int = 20) -> dict[str, object]:
    """How long after a capture the command given in response to it shows up as a label.

    ``expert[k]`` is what the sim's expert decided from the world at capture ``k`` (its plan, no
    delay or noise); ``applied[k]`` is the command the agent applied at capture ``k``, i.e. the
    label. For each lag ``L`` in frames this measures how often ``applied[k + L]`` equals
    ``expert[k]``; the lag with the best agreement is the response latency, and the shift that
    labels a frame with the response to what it shows. Frames without an expert label are skipped.
    """
    t = np.asarray(capture_ns, np.int64)
    a = np.round(np.asarray(applied, np.float64), 1)
    e = np.round(np.asarray(expert, np.float64), 1)
    n = len(t)
    if n < 2:
        raise ValueError("need at least two frames")
    period_ms = float(np.median(np.diff(t))) / 1e6
    rows = []
    for lag in range(0, min(max_lag, n - 1) + 1):
        ok = np.isfinite(e[: n - lag])
        if not ok.any():
            raise ValueError("no frame carries an expert label")
        agree = float((a[lag:][ok] == e[: n - lag][ok]).mean())
        mae = float(np.abs(a[lag:][ok] - e[: n - lag][ok]).mean())
        rows.append({"lag_frames": lag, "lag_ms": round(lag * period_ms, 1), "agreement": round(agree, 4), "mae": round(mae, 4)})
    best = max(rows, key=lambda r: (r["agreement"], -r["lag_frames"]))
    return {"period_ms": round(period_ms, 2), "best": best, "by_lag": rows}

