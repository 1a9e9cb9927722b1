"""SQL for training runs: one row per run, its files live in ``<data>/runs/<id>/``.

Statuses: created -> queued -> training -> trained | stopped | early_stopped | cancelled | failed;
``evaluated`` once test metrics are stored. ``metrics`` holds a JSON summary of the test metrics.
Rows come back as :class:`RunRow` with the JSON columns decoded.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Any

from server.catalog.db import Catalog

_NOW = "strftime('%Y-%m-%dT%H:%M:%fZ','now')"
_UPDATABLE = {"status", "epochs_done", "best_val_loss", "best_epoch", "metrics", "note", "dataset_hash"}


@dataclass(frozen=True)
class RunRow:
    """One row of ``runs``, fields in column order (the API answers :meth:`to_dict`)."""

    id: str
    dataset_id: str
    dataset_hash: str | None
    model: str
    config: dict[str, Any]
    """The training config (``server.learn.config.TrainConfig.to_dict``)."""
    status: str
    created_at: str
    updated_at: str
    epochs_done: int
    best_val_loss: float | None
    best_epoch: int | None
    metrics: dict[str, Any] | None
    """The test metrics' summary, once evaluated (``server.learn.service.metrics_summary``)."""
    note: str | None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _row(row: Any) -> RunRow | None:
    if row is None:
        return None
    d = dict(row)
    d["config"] = json.loads(d["config"]) if d["config"] else {}
    d["metrics"] = json.loads(d["metrics"]) if d["metrics"] else None
    return RunRow(**d)


def create_run(catalog: Catalog, run_id: str, dataset_id: str, dataset_hash: str | None, model: str,
               config: dict[str, Any], status: str = "created") -> RunRow:
    catalog.conn.execute(
        "INSERT INTO runs (id, dataset_id, dataset_hash, model, config, status) VALUES (?, ?, ?, ?, ?, ?)",
        (run_id, dataset_id, dataset_hash, model, json.dumps(config), status),
    )
    run = get_run(catalog, run_id)
    assert run is not None
    return run


def get_run(catalog: Catalog, run_id: str) -> RunRow | None:
    return _row(catalog.conn.execute("SELECT * FROM runs WHERE id = ?", (run_id,)).fetchone())


def list_runs(catalog: Catalog, limit: int = 200) -> list[RunRow]:
    rows = catalog.conn.execute("SELECT * FROM runs ORDER BY created_at DESC, id DESC LIMIT ?", (limit,)).fetchall()
    return [r for r in map(_row, rows) if r is not None]


def update_run(catalog: Catalog, run_id: str, **fields: Any) -> None:
    """Set the given columns (status, epochs_done, best_val_loss, best_epoch, metrics, note, dataset_hash)."""
    bad = set(fields) - _UPDATABLE
    if bad:
        raise ValueError(f"cannot update run columns {sorted(bad)}")
    if not fields:
        return
    values = [json.dumps(v) if k == "metrics" and v is not None else v for k, v in fields.items()]
    sets = ", ".join(f"{k} = ?" for k in fields)
    catalog.conn.execute(f"UPDATE runs SET {sets}, updated_at = {_NOW} WHERE id = ?", (*values, run_id))


def delete_run(catalog: Catalog, run_id: str) -> bool:
    return catalog.conn.execute("DELETE FROM runs WHERE id = ?", (run_id,)).rowcount > 0


def dataset_refs(catalog: Catalog) -> list[tuple[str, str, str]]:
    """(run id, dataset id, its config's ``dataset`` folder or "") of every run, by run id: what
    deleting a dataset checks (a run made from a folder names it only in its config)."""
    out = []
    for r in catalog.conn.execute("SELECT id, dataset_id, config FROM runs ORDER BY id").fetchall():
        try:
            cfg = json.loads(r["config"]) if r["config"] else {}
        except json.JSONDecodeError:
            cfg = {}
        folder = cfg.get("dataset") if isinstance(cfg, dict) else None
        out.append((r["id"], r["dataset_id"], folder if isinstance(folder, str) else ""))
    return out
