"""SQL of the ``edits`` table (migration 002): a session's edits with a linear undo/redo history.

Validation (ranges, overlaps, levels) is :func:`server.curate.edit_rules.check_new`; it runs inside
the same write transaction as the insert, so two browsers editing one session cannot both add
overlapping edits.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from server.catalog.db import Catalog
from server.curate.edit_rules import Edit, check_new


@dataclass
class EditRow:
    """One stored edit and its place in the session's history."""

    id: int
    session_id: str
    pos: int
    kind: str
    start: int
    end: int
    angular: float | None
    note: str
    state: str
    created_at: str

    def edit(self) -> Edit:
        return Edit(self.kind, self.start, self.end, self.angular, self.id, self.note)

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id, "session_id": self.session_id, "pos": self.pos, "kind": self.kind,
            "start": self.start, "end": self.end, "angular": self.angular, "note": self.note,
            "state": self.state, "created_at": self.created_at,
        }  # fmt: skip


def _row(r: Any) -> EditRow:
    return EditRow(
        id=r["id"], session_id=r["session_id"], pos=r["pos"], kind=r["kind"], start=r["start_frame"],
        end=r["end_frame"], angular=r["angular"], note=r["note"], state=r["state"], created_at=r["created_at"],
    )  # fmt: skip


def list_edits(catalog: Catalog, session_id: str, include_undone: bool = False) -> list[EditRow]:
    """A session's edits in the order they were made (active ones only unless asked)."""
    sql = "SELECT * FROM edits WHERE session_id = ?"
    if not include_undone:
        sql += " AND state = 'active'"
    return [_row(r) for r in catalog.conn.execute(sql + " ORDER BY pos", (session_id,)).fetchall()]


def active_edits(catalog: Catalog, session_id: str) -> list[Edit]:
    return [r.edit() for r in list_edits(catalog, session_id)]


def add(catalog: Catalog, session_id: str, edit: Edit, n_frames: int) -> EditRow:
    """Validate and store a new edit on top of the active ones; the redo history is dropped.

    Raises :class:`server.curate.edit_rules.EditError` (nothing is stored then).
    """
    with catalog.transaction() as tx:
        active = [_row(r).edit() for r in tx.execute(
            "SELECT * FROM edits WHERE session_id = ? AND state = 'active' ORDER BY pos", (session_id,)
        ).fetchall()]  # fmt: skip
        edit = check_new(n_frames, active, edit)
        tx.execute("DELETE FROM edits WHERE session_id = ? AND state = 'undone'", (session_id,))
        (top,) = tx.execute("SELECT COALESCE(MAX(pos), 0) FROM edits WHERE session_id = ?", (session_id,)).fetchone()
        cur = tx.execute(
            "INSERT INTO edits (session_id, pos, kind, start_frame, end_frame, angular, note) VALUES (?, ?, ?, ?, ?, ?, ?)",
            (session_id, top + 1, edit.kind, edit.start, edit.end, edit.angular, edit.note),
        )
        new_id = cur.lastrowid
        row = tx.execute("SELECT * FROM edits WHERE id = ?", (new_id,)).fetchone()
    return _row(row)


def undo(catalog: Catalog, session_id: str) -> EditRow | None:
    """Mark the latest active edit undone; return it, or None when there is nothing to undo."""
    with catalog.transaction() as tx:
        r = tx.execute(
            "SELECT * FROM edits WHERE session_id = ? AND state = 'active' ORDER BY pos DESC LIMIT 1", (session_id,)
        ).fetchone()
        if r is None:
            return None
        tx.execute("UPDATE edits SET state = 'undone' WHERE id = ?", (r["id"],))
    row = _row(r)
    row.state = "undone"
    return row


def redo(catalog: Catalog, session_id: str) -> EditRow | None:
    """Re-activate the earliest undone edit; return it, or None when there is nothing to redo."""
    with catalog.transaction() as tx:
        r = tx.execute(
            "SELECT * FROM edits WHERE session_id = ? AND state = 'undone' ORDER BY pos LIMIT 1", (session_id,)
        ).fetchone()
        if r is None:
            return None
        tx.execute("UPDATE edits SET state = 'active' WHERE id = ?", (r["id"],))
    row = _row(r)
    row.state = "active"
    return row


def history(catalog: Catalog, session_id: str) -> dict[str, int]:
    """How many steps can be undone and redone."""
    rows = catalog.conn.execute(
        "SELECT state, COUNT(*) AS n FROM edits WHERE session_id = ? GROUP BY state", (session_id,)
    ).fetchall()
    counts = {r["state"]: r["n"] for r in rows}
    return {"can_undo": counts.get("active", 0), "can_redo": counts.get("undone", 0)}


def counts_by_session(catalog: Catalog) -> dict[str, int]:
    """Number of active edits per session (for the sessions list)."""
    rows = catalog.conn.execute(
        "SELECT session_id, COUNT(*) AS n FROM edits WHERE state = 'active' GROUP BY session_id"
    ).fetchall()
    return {r["session_id"]: r["n"] for r in rows}
