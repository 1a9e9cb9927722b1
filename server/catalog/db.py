"""Opening the catalog database and applying its numbered migrations.

The catalog is one SQLite file in WAL mode. Schema changes are numbered SQL files in
``migrations/`` (``001_sessions.sql``, ``002_...``), applied once each, in order, inside a
transaction, and recorded in ``schema_migrations``. Each area of steerlab keeps its queries in
a module of this package next to this one; nothing outside the package writes SQL.
"""

from __future__ import annotations

import sqlite3
import threading
from contextlib import contextmanager
from importlib import resources
from pathlib import Path
from typing import Iterator


class CatalogError(RuntimeError):
    """The catalog cannot be opened or migrated."""


def _migrations() -> list[tuple[int, str, str]]:
    """All migration files as (number, name, sql), sorted by number."""
    out = []
    for entry in resources.files("server.catalog.migrations").iterdir():
        name = entry.name
        if not name.endswith(".sql"):
            continue
        try:
            number = int(name.split("_", 1)[0])
        except ValueError:
            raise CatalogError(f"migration file {name!r} must start with a number") from None
        out.append((number, name, entry.read_text(encoding="utf-8")))
    out.sort()
    numbers = [n for n, _, _ in out]
    if len(set(numbers)) != len(numbers):
        raise CatalogError(f"duplicate migration numbers: {numbers}")
    return out


class Catalog:
    """A handle on ``catalog.db``. Thread-safe: one connection per thread.

    Connections use WAL, foreign keys on, and a busy timeout so that job processes and the
    web process can share the file.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._local = threading.local()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.migrate()

    def _open(self) -> sqlite3.Connection:
        try:
            conn = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
        except sqlite3.Error as exc:
            raise CatalogError(f"cannot open catalog {self.path}: {exc}") from exc
        conn.row_factory = sqlite3.Row
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA foreign_keys=ON")
        conn.execute("PRAGMA synchronous=NORMAL")
        return conn

    @property
    def conn(self) -> sqlite3.Connection:
        """This thread's connection (autocommit; use :meth:`transaction` to group writes)."""
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = self._local.conn = self._open()
        return conn

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """A write transaction: committed on success, rolled back on any exception."""
        conn = self.conn
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    def migrate(self) -> list[str]:
        """Apply pending migrations; return the names of those applied."""
        conn = self.conn
        conn.execute(
            "CREATE TABLE IF NOT EXISTS schema_migrations (number INTEGER PRIMARY KEY, name TEXT NOT NULL,"
            " applied_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ','now')))"
        )
        done = {row[0] for row in conn.execute("SELECT number FROM schema_migrations")}
        applied = []
        for number, name, sql in _migrations():
            if number in done:
                continue
            try:
                with self.transaction() as tx:
                    for statement in _split_sql(sql):
                        tx.execute(statement)
                    tx.execute("INSERT INTO schema_migrations (number, name) VALUES (?, ?)", (number, name))
            except sqlite3.Error as exc:
                raise CatalogError(f"migration {name} failed: {exc}") from exc
            applied.append(name)
        return applied

    def close(self) -> None:
        """Close this thread's connection."""
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            conn.close()
            self._local.conn = None


def _split_sql(sql: str) -> list[str]:
    """Split a migration into statements (``executescript`` would commit implicitly)."""
    statements, buf = [], []
    for line in sql.splitlines():
        buf.append(line)
        joined = "\n".join(buf).strip()
        if joined.endswith(";") and sqlite3.complete_statement(joined):
            statements.append(joined)
            buf = []
    tail = "\n".join(buf).strip()
    if tail:
        statements.append(tail)
    return statements
