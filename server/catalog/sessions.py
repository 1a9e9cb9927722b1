"""SQL of the ``sessions`` table (migration 001): every query on recorded sessions.

Rows come back as :class:`SessionRow` with JSON columns decoded. Writers are the recorder
(insert at start, progress while recording, final counts at stop or recovery); readers are
the CLI, the API and curation.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from typing import Any, Iterable

from server.catalog.db import Catalog

STATUSES = ("recording", "complete", "recovered", "failed")

_COLUMNS = (
    "id", "robot_id", "operator", "world", "seed", "started_at", "ended_at", "duration_s", "first_capture_ns",
    "last_capture_ns", "frames", "bytes", "lost_gap", "lost_overflow", "lost_crash", "lost_bad", "dropped_other", "status",
    "recovered", "path", "crashed_path", "thumbnail", "metadata", "label_histogram", "error", "deleted_at",
    "updated_at",
)  # fmt: skip
_JSON = ("metadata", "label_histogram")
# Columns the recorder may update after insert.
_UPDATABLE = frozenset(_COLUMNS) - {"id", "updated_at"}


def utc_now_iso() -> str:
    """The current time as the catalog writes it: ISO-8601 UTC with milliseconds and a Z."""
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


@dataclass
class SessionRow:
    """One row of ``sessions``."""

    id: str
    robot_id: str
    started_at: str
    path: str
    status: str = "recording"
    operator: str | None = None
    world: str | None = None
    seed: int | None = None
    ended_at: str | None = None
    duration_s: float | None = None
    first_capture_ns: int | None = None
    last_capture_ns: int | None = None
    frames: int = 0
    bytes: int = 0
    lost_gap: int = 0
    lost_overflow: int = 0
    lost_crash: int = 0
    lost_bad: int = 0
    dropped_other: int = 0
    recovered: bool = False
    crashed_path: str | None = None
    thumbnail: str | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    label_histogram: dict[str, int] = field(default_factory=dict)
    error: str | None = None
    deleted_at: str | None = None
    updated_at: str | None = None

    @property
    def lost(self) -> int:
        """Every frame that the agent sent and the file does not hold, whatever the cause."""
        return self.lost_gap + self.lost_overflow + self.lost_crash + self.lost_bad

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["lost"] = self.lost
        return d


def _encode(column: str, value: Any) -> Any:
    if column in _JSON:
        return json.dumps(value or {}, separators=(",", ":"), default=str)
    if column == "recovered":
        return int(bool(value))
    return value


def _row(r: Any) -> SessionRow:
    d = {k: r[k] for k in r.keys()}
    for k in _JSON:
        d[k] = json.loads(d[k]) if d[k] else {}
    d["recovered"] = bool(d["recovered"])
    return SessionRow(**d)


def insert(catalog: Catalog, row: SessionRow) -> None:
    """Add a new session (normally with status ``recording``)."""
    values = {k: v for k, v in asdict(row).items() if k != "updated_at"}
    cols = list(values)
    catalog.conn.execute(
        f"INSERT INTO sessions ({', '.join(cols)}) VALUES ({', '.join('?' for _ in cols)})",
        [_encode(c, values[c]) for c in cols],
    )


def update(catalog: Catalog, session_id: str, **fields: Any) -> None:
    """Set some columns of one session; unknown column names raise ValueError."""
    bad = set(fields) - _UPDATABLE
    if bad:
        raise ValueError(f"not updatable session columns: {sorted(bad)}")
    if "status" in fields and fields["status"] not in STATUSES:
        raise ValueError(f"bad status {fields['status']!r}")
    if not fields:
        return
    cols = list(fields)
    sets = ", ".join(f"{c} = ?" for c in cols)
    catalog.conn.execute(
        f"UPDATE sessions SET {sets}, updated_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = ?",
        [*(_encode(c, fields[c]) for c in cols), session_id],
    )


def delete(catalog: Catalog, session_id: str) -> bool:
    """Remove one session's row (its edits go with it); whether there was one. Datasets keep
    their ``dataset_sessions`` rows: a dataset outlives a purged session."""
    return catalog.conn.execute("DELETE FROM sessions WHERE id = ?", (session_id,)).rowcount > 0


def get(catalog: Catalog, session_id: str) -> SessionRow | None:
    r = catalog.conn.execute("SELECT * FROM sessions WHERE id = ?", (session_id,)).fetchone()
    return _row(r) if r else None


def find(catalog: Catalog, prefix: str) -> list[SessionRow]:
    """Sessions whose id starts with ``prefix`` (so that users can type a unique prefix)."""
    escaped = prefix.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
    rows = catalog.conn.execute(
        "SELECT * FROM sessions WHERE id LIKE ? ESCAPE '\\' ORDER BY id", (escaped + "%",)
    ).fetchall()
    return [_row(r) for r in rows]


def list_sessions(
    catalog: Catalog,
    *,
    status: str | Iterable[str] | None = None,
    robot_id: str | None = None,
    include_deleted: bool = False,
    newest_first: bool = True,
    limit: int | None = None,
) -> list[SessionRow]:
    """Sessions, filtered; the trash (``deleted_at`` set) is left out unless asked for."""
    where: list[str] = []
    args: list[Any] = []
    if status is not None:
        wanted = [status] if isinstance(status, str) else list(status)
        where.append(f"status IN ({', '.join('?' for _ in wanted)})")
        args += wanted
    if robot_id is not None:
        where.append("robot_id = ?")
        args.append(robot_id)
    if not include_deleted:
        where.append("deleted_at IS NULL")
    sql = "SELECT * FROM sessions"
    if where:
        sql += " WHERE " + " AND ".join(where)
    way = "DESC" if newest_first else "ASC"
    # recording order: ids made in the same second differ only in their random suffix
    sql += f" ORDER BY started_at {way}, id {way}"
    if limit is not None:
        sql += " LIMIT ?"
        args.append(int(limit))
    return [_row(r) for r in catalog.conn.execute(sql, args).fetchall()]


def unfinished(catalog: Catalog) -> list[SessionRow]:
    """Sessions still marked ``recording``: live in some process, or left by a crash."""
    return list_sessions(catalog, status="recording", include_deleted=True, newest_first=False)
