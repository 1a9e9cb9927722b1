"""SQL of the ``datasets`` and ``dataset_sessions`` tables (migration 002).

A row is written once, after the dataset's folder is complete (:mod:`server.datasets.build`);
datasets are immutable, so there is no update. :func:`delete` removes a row and its sessions in
one transaction, with the caller's checks and folder move inside it (:mod:`server.datasets.delete`).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from server.catalog.db import Catalog


@dataclass
class DatasetRow:
    id: str
    hash: str
    frames: int
    path: str
    name: str = ""
    card: dict[str, Any] = field(default_factory=dict)
    created_at: str | None = None
    sessions: list[str] = field(default_factory=list)

    def to_dict(self, with_card: bool = True) -> dict[str, Any]:
        d = {"id": self.id, "name": self.name, "hash": self.hash, "frames": self.frames, "path": self.path,
             "created_at": self.created_at, "sessions": self.sessions}
        if with_card:
            d["card"] = self.card
        else:
            d["counts"] = self.card.get("counts", {})
            d["split"] = self.card.get("split", {})
            d["latency_shift_ms"] = self.card.get("latency_shift_ms", 0)
        return d


def _row(catalog: Catalog, r: Any) -> DatasetRow:
    sessions = [s["session_id"] for s in catalog.conn.execute(
        "SELECT session_id FROM dataset_sessions WHERE dataset_id = ? ORDER BY position", (r["id"],)
    ).fetchall()]  # fmt: skip
    return DatasetRow(id=r["id"], name=r["name"], hash=r["hash"], frames=r["frames"], path=r["path"],
                      card=json.loads(r["card"]), created_at=r["created_at"], sessions=sessions)


def insert(catalog: Catalog, row: DatasetRow, session_frames: list[tuple[str, int]]) -> None:
    """Record a finished dataset and the sessions (with their frame counts) it holds."""
    with catalog.transaction() as tx:
        tx.execute(
            "INSERT INTO datasets (id, name, hash, frames, path, card) VALUES (?, ?, ?, ?, ?, ?)",
            (row.id, row.name, row.hash, row.frames, row.path, json.dumps(row.card)),
        )
        tx.executemany(
            "INSERT INTO dataset_sessions (dataset_id, session_id, position, frames) VALUES (?, ?, ?, ?)",
            [(row.id, sid, i, n) for i, (sid, n) in enumerate(session_frames)],
        )


def delete(catalog: Catalog, dataset_id: str, inside: Callable[[DatasetRow], None] | None = None) -> DatasetRow | None:
    """Remove the dataset ``dataset_id`` and its ``dataset_sessions`` rows in one write transaction;
    return the row removed, or None when there is no such dataset (nothing changes).

    ``inside(row)`` runs in that transaction after the deletes and before the commit, holding the
    catalog's write lock: the caller's last checks (nobody may queue a job meanwhile) and its
    folder move go there. If it raises, the transaction rolls back, so the rows stay, and the
    exception propagates.
    """
    with catalog.transaction() as tx:
        r = tx.execute("SELECT * FROM datasets WHERE id = ?", (dataset_id,)).fetchone()
        if r is None:
            return None
        row = _row(catalog, r)
        tx.execute("DELETE FROM dataset_sessions WHERE dataset_id = ?", (dataset_id,))
        tx.execute("DELETE FROM datasets WHERE id = ?", (dataset_id,))
        if inside is not None:
            inside(row)
    return row


def get(catalog: Catalog, dataset_id: str) -> DatasetRow | None:
    r = catalog.conn.execute("SELECT * FROM datasets WHERE id = ?", (dataset_id,)).fetchone()
    return _row(catalog, r) if r else None


def find(catalog: Catalog, prefix: str) -> list[DatasetRow]:
    """Datasets whose id starts with ``prefix``."""
    escaped = prefix.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
    rows = catalog.conn.execute(
        "SELECT * FROM datasets WHERE id LIKE ? ESCAPE '\\' ORDER BY id", (escaped + "%",)
    ).fetchall()
    return [_row(catalog, r) for r in rows]


def list_datasets(catalog: Catalog) -> list[DatasetRow]:
    """All datasets, newest first."""
    rows = catalog.conn.execute("SELECT * FROM datasets ORDER BY created_at DESC, id DESC").fetchall()
    return [_row(catalog, r) for r in rows]


def by_hash(catalog: Catalog, content_hash: str) -> list[DatasetRow]:
    rows = catalog.conn.execute("SELECT * FROM datasets WHERE hash = ? ORDER BY id", (content_hash,)).fetchall()
    return [_row(catalog, r) for r in rows]


def for_session(catalog: Catalog, session_id: str) -> list[str]:
    """Ids of the datasets built from a session."""
    rows = catalog.conn.execute(
        "SELECT dataset_id FROM dataset_sessions WHERE session_id = ? ORDER BY dataset_id", (session_id,)
    ).fetchall()
    return [r["dataset_id"] for r in rows]
