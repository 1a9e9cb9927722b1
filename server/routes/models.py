"""Response models of the JSON routes: what the UI reads, described in the OpenAPI spec (``/docs``).

Only the shapes several routes share live here; a route's own models sit beside it.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict


class Open(BaseModel):
    """A JSON object with these fields and possibly more (passed through as they are): for
    answers whose inner parts are free-form, such as metrics, cards and summaries."""

    model_config = ConfigDict(extra="allow")


class RunView(BaseModel):
    """A row of the training runs (``server/catalog/runs.py``), as a model for
    ``RunDetail`` to extend; routes that answer the row alone answer ``RunRow`` itself."""

    id: str
    dataset_id: str
    dataset_hash: str | None
    model: str
    config: dict[str, Any]
    status: str
    created_at: str
    updated_at: str
    epochs_done: int
    best_val_loss: float | None
    best_epoch: int | None
    metrics: dict[str, Any] | None
    """The test metrics' summary, once evaluated."""
    note: str | None


class ControlView(BaseModel):
    """A robot's control channel (``server/link/control.py``): level, motion and lease."""

    type: Literal["control"]
    robot_id: str
    level: int
    """The steering level, -3..3 (``/api/steering``)."""
    going: bool
    autopilot: bool
    linear: float
    angular: float
    mode: str
    stop_reason: str | None
    seq: int | None
    """The last command's sequence number."""
    operator: str | None
    """Who holds the lease."""
    operator_cid: int | None
    viewers: int


class RecordingStatus(BaseModel):
    """A running recording's live counts (``server/recording/session.py``)."""

    session_id: str
    robot_id: str
    elapsed_s: float
    frames: int
    durable_frames: int
    received: int
    queued: int
    bytes: int
    duration_s: float
    lost_gap: int
    lost_overflow: int
    lost_bad: int
    dropped_other: int
    seq_resets: int
    path: str
    error: str | None


class SessionView(BaseModel):
    """A row of the sessions (``server/catalog/sessions.py``), with ``lost`` summed."""

    id: str
    robot_id: str
    started_at: str
    path: str
    status: str
    operator: str | None
    world: str | None
    seed: int | None
    ended_at: str | None
    duration_s: float | None
    first_capture_ns: int | None
    last_capture_ns: int | None
    frames: int
    bytes: int
    lost_gap: int
    lost_overflow: int
    lost_crash: int
    lost_bad: int
    dropped_other: int
    recovered: bool
    crashed_path: str | None
    thumbnail: str | None
    metadata: dict[str, Any]
    label_histogram: dict[str, int]
    """Frames per steering level key (``/api/steering``)."""
    error: str | None
    deleted_at: str | None
    updated_at: str | None
    lost: int
    """Every frame the agent sent that the file does not hold."""
