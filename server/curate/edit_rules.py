"""The edit model: trims, excluded ranges and relabels, and their exact effect on a session.

A session's *effective frames* are its recording plus its active edits. Frames are addressed by
their index in the recording (0..n-1, in capture order); every range is half-open
``[start, end)``. The rules, checked by :func:`check_new` before an edit is stored:

- ``trim`` keeps ``[start, end)``. A session has one trim in effect: the latest active one
  (a new trim replaces the previous one, and undoing it brings the previous one back).
- ``exclude`` removes ``[start, end)``. Two excludes may not overlap.
- ``relabel`` sets the angular velocity of ``[start, end)`` to one of the steering levels.
  Two relabels may not overlap. A relabel may overlap an exclude (the excluded frames stay
  excluded and are not counted as changed).

:func:`apply` computes the keep mask, the effective labels and, per edit, exactly how many
frames it removes or changes, with every removed frame counted by exactly one edit (trim
first, then the excludes, which are disjoint).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robot_agent.safety import STEERING_LEVELS as LEVELS

KINDS = ("trim", "exclude", "relabel")
_LEVEL_TOL = 1e-6


class EditError(ValueError):
    """An edit that cannot be applied; the message says why, in words for the user."""


class InvalidRange(EditError):
    """Start/end outside the recording, reversed or empty."""


class OverlappingEdit(EditError):
    """The edit overlaps another active edit of a kind that may not overlap it."""


class InvalidEdit(EditError):
    """Unknown kind, or a relabel value that is not a steering level."""


@dataclass(frozen=True)
class Edit:
    """One edit. ``angular`` is set for relabels only; ``id`` is the catalog's id once stored."""

    kind: str
    start: int
    end: int
    angular: float | None = None
    id: int | None = None
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"kind": self.kind, "start": self.start, "end": self.end}
        if self.angular is not None:
            d["angular"] = self.angular
        if self.id is not None:
            d["id"] = self.id
        if self.note:
            d["note"] = self.note
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Edit:
        ang = d.get("angular")
        return cls(
            kind=str(d["kind"]),
            start=int(d["start"]),
            end=int(d["end"]),
            angular=None if ang is None else float(ang),
            id=None if d.get("id") is None else int(d["id"]),
            note=str(d.get("note") or ""),
        )


def snap_level(angular: float) -> float:
    """The steering level equal to ``angular`` (within 1e-6), or raise InvalidEdit."""
    for lv in LEVELS:
        if abs(float(angular) - lv) <= _LEVEL_TOL:
            return lv
    raise InvalidEdit(f"relabel value {angular} is not a steering level; use one of {list(LEVELS)}")


def normalize(edit: Edit) -> Edit:
    """Validate the parts of an edit that need no context; snap a relabel to its level."""
    if edit.kind not in KINDS:
        raise InvalidEdit(f"unknown edit kind {edit.kind!r}; use one of {list(KINDS)}")
    if edit.kind == "relabel":
        if edit.angular is None:
            raise InvalidEdit("a relabel needs an angular velocity level")
        return Edit(edit.kind, int(edit.start), int(edit.end), snap_level(edit.angular), edit.id, edit.note)
    if edit.angular is not None:
        raise InvalidEdit(f"a {edit.kind} takes no angular value")
    return Edit(edit.kind, int(edit.start), int(edit.end), None, edit.id, edit.note)


def _overlaps(a: Edit, b: Edit) -> bool:
    return a.start < b.end and b.start < a.end


def check_new(n_frames: int, active: Sequence[Edit], new: Edit) -> Edit:
    """Validate ``new`` against a recording of ``n_frames`` and the active edits; return it normalized.

    Raises :class:`InvalidRange`, :class:`OverlappingEdit` or :class:`InvalidEdit`.
    """
    new = normalize(new)
    if n_frames <= 0:
        raise InvalidRange("the recording has no frames to edit")
    if new.start < 0 or new.end > n_frames or new.start >= new.end:
        raise InvalidRange(
            f"{new.kind} range [{new.start}, {new.end}) is invalid: it must satisfy 0 <= start < end <= {n_frames}"
            f" (frames are numbered 0..{n_frames - 1}, end is exclusive)"
        )
    if new.kind in ("exclude", "relabel"):
        for old in active:
            if old.kind == new.kind and _overlaps(old, new):
                lo, hi = max(old.start, new.start), min(old.end, new.end)
                raise OverlappingEdit(
                    f"{new.kind} [{new.start}, {new.end}) overlaps {old.kind}"
                    f"{'' if old.id is None else ' #' + str(old.id)} [{old.start}, {old.end}) on frames"
                    f" [{lo}, {hi}); undo or change that edit first"
                )
    return new


@dataclass
class EditEffect:
    """What one edit does to the effective session."""

    edit: Edit
    removes: int = 0  # frames this edit takes out (each removed frame counted once, by one edit)
    changes: int = 0  # relabel: kept frames whose label it actually changes
    frames: int = 0  # relabel: kept frames in its range (changed or already at that level)
    superseded: bool = False  # trim replaced by a later trim

    def to_dict(self) -> dict[str, Any]:
        return {**self.edit.to_dict(), "removes": self.removes, "changes": self.changes, "frames": self.frames,
                "superseded": self.superseded}


@dataclass
class Effective:
    """A recording plus its edits: which frames remain and with which labels."""

    n_frames: int
    keep: np.ndarray  # bool (n,)
    labels: np.ndarray  # float64 (n,): recorded angular velocity with relabels applied
    relabeled: np.ndarray  # bool (n,)
    effects: list[EditEffect] = field(default_factory=list)
    trim: tuple[int, int] | None = None

    @property
    def kept(self) -> int:
        return int(self.keep.sum())

    @property
    def indices(self) -> np.ndarray:
        """Recording indices of the effective frames, ascending."""
        return np.flatnonzero(self.keep)

    def summary(self) -> dict[str, Any]:
        return {
            "recorded": self.n_frames,
            "effective": self.kept,
            "removed": self.n_frames - self.kept,
            "relabeled": int((self.relabeled & self.keep).sum()),
            "trim": list(self.trim) if self.trim else None,
            "edits": [e.to_dict() for e in self.effects],
        }


def apply(n_frames: int, edits: Iterable[Edit], labels: np.ndarray | None = None) -> Effective:
    """Apply active edits (in the order they were made) to a recording of ``n_frames``.

    ``labels`` are the recorded angular velocities (zeros when not given). Edits are assumed
    valid (see :func:`check_new`); an invalid one raises EditError rather than being ignored.
    """
    edits = list(edits)
    base = np.zeros(n_frames, np.float64) if labels is None else np.asarray(labels, np.float64).copy()
    if base.shape != (n_frames,):
        raise ValueError(f"labels have shape {base.shape}, expected ({n_frames},)")
    for i, e in enumerate(edits):
        check_new(n_frames, edits[:i], e)
    effects = [EditEffect(e) for e in edits]
    keep = np.ones(n_frames, bool)
    trims = [fx for fx in effects if fx.edit.kind == "trim"]
    trim = None
    if trims:
        for fx in trims[:-1]:
            fx.superseded = True
        t = trims[-1]
        trim = (t.edit.start, t.edit.end)
        keep[: t.edit.start] = False
        keep[t.edit.end :] = False
        t.removes = n_frames - (t.edit.end - t.edit.start)
    for fx in effects:
        if fx.edit.kind == "exclude":
            seg = keep[fx.edit.start : fx.edit.end]
            fx.removes = int(seg.sum())
            seg[:] = False
    out = base.copy()
    relabeled = np.zeros(n_frames, bool)
    for fx in effects:
        if fx.edit.kind == "relabel":
            assert fx.edit.angular is not None, "check_new gives every relabel its level"
            s, end, lv = fx.edit.start, fx.edit.end, float(fx.edit.angular)
            kept = keep[s:end]
            fx.frames = int(kept.sum())
            fx.changes = int((kept & (np.abs(base[s:end] - lv) > _LEVEL_TOL)).sum())
            out[s:end] = lv
            relabeled[s:end] = True
    return Effective(n_frames, keep, out, relabeled, effects, trim)


def ranges_of(mask: np.ndarray) -> list[tuple[int, int]]:
    """The maximal half-open runs of True in a boolean mask."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(d[::2], d[1::2])]
