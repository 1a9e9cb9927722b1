"""Torch-free helpers shared by the web routes, the CLI and the worker: run ids, folders, progress.

Nothing here imports torch, so ``server.routes.runs`` can create runs and stream progress.
"""

from __future__ import annotations

import json
import secrets
import time
from pathlib import Path
from typing import Any

from server.catalog import Catalog
from server.catalog import runs as R
from server.learn.config import TrainConfig
from server.settings import DataDir


def new_run_id(model: str) -> str:
    """``<model>-<UTC yyyymmdd-hhmmss>-<4 hex>``: sortable, readable, unique enough."""
    return f"{model}-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}-{secrets.token_hex(2)}"


def dataset_dir(paths: DataDir, dataset_id: str) -> Path:
    if not dataset_id or "/" in dataset_id or dataset_id.startswith("."):
        raise ValueError(f"bad dataset id {dataset_id!r}")
    return paths.datasets / dataset_id


def read_card(path: Path) -> dict[str, Any]:
    card = path / "card.json"
    if not (path / "labels.npy").exists():
        raise FileNotFoundError(f"no dataset at {path}")
    return json.loads(card.read_text()) if card.exists() else {"id": path.name}


def run_dir(paths: DataDir, run_id: str) -> Path:
    if not run_id or "/" in run_id or run_id.startswith("."):
        raise ValueError(f"bad run id {run_id!r}")
    return paths.runs / run_id


def create_run(catalog: Catalog, paths: DataDir, dataset_id: str, run_id: str | None = None, **config: Any) -> R.RunRow:
    """Register a new run: validate the config, write ``runs/<id>/config.json``, insert the row."""
    ds_path = dataset_dir(paths, dataset_id)
    card = read_card(ds_path)
    cfg = TrainConfig(dataset=str(ds_path), **config)
    run_id = run_id or new_run_id(cfg.model)
    folder = run_dir(paths, run_id)
    folder.mkdir(parents=True, exist_ok=False)
    (folder / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    return R.create_run(catalog, run_id, str(card.get("id", dataset_id)), card.get("hash"), cfg.model, cfg.to_dict())


def read_progress(folder: Path, offset: int = 0, limit_bytes: int = 2_000_000) -> tuple[list[dict[str, Any]], int]:
    """Complete JSON lines of progress.jsonl from byte ``offset``; returns (events, next offset)."""
    path = folder / "progress.jsonl"
    if not path.exists():
        return [], offset
    with open(path, "rb") as f:
        f.seek(offset)
        chunk = f.read(limit_bytes)
    end = chunk.rfind(b"\n")
    if end < 0:
        return [], offset
    events = []
    for line in chunk[: end + 1].splitlines():
        try:
            events.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return events, offset + end + 1


def append_progress(folder: Path, event: dict[str, Any]) -> None:
    """Append one event (with its time) to the run's progress.jsonl, as training does, so that
    the Run page sees later stages (evaluating, writing the report, exporting) as they start."""
    with open(folder / "progress.jsonl", "a", encoding="utf-8") as f:
        f.write(json.dumps({"t": round(time.time(), 3), **event}) + "\n")


def metrics_summary(metrics: dict[str, Any]) -> dict[str, Any]:
    """The part of metrics.json stored in the catalog row (Tables 2 and 3 numbers, VS = R^2)."""
    keys = ("mae", "rmse", "medae", "vs_r2", "explained_variance", "precision")
    out: dict[str, Any] = {mode: {k: m.get(k) for k in keys} for mode, m in metrics["modes"].items()}
    inf = metrics.get("inference") or {}
    fwd = inf.get("forward") or {}
    out["inference_ms"] = fwd.get("mean_ms")
    out["inference_median_ms"] = fwd.get("median_ms", inf.get("median_ms"))
    out["end_to_end_ms"] = (inf.get("end_to_end") or {}).get("mean_ms")
    out["inference_device"] = inf.get("name")
    out["inference_precision"] = inf.get("precision", inf.get("amp"))
    out["scoring_version"] = int((metrics.get("scoring") or {}).get("version", 1))
    return out
