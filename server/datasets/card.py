"""The dataset card (``card.json``): what a dataset holds and everything needed to rebuild it.

Keys: ``id``, ``name``, ``hash``, ``counts``, ``label_distribution`` (per split and all),
``sessions`` (each with the edits applied, frames used, recording size), ``split`` (mode,
seed, block length, fractions), ``latency_shift_ms``, ``label`` (``applied`` or ``expert``), ``build_config``, ``stats``,
``layout`` (files, dtypes, shapes), ``build`` (elapsed time, frames/s), ``created_at`` and
``software_version``. The hash covers content only, never timestamps.
"""

from __future__ import annotations

import json
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from robot_agent import software_version
from server.datasets.split import FRACTIONS, label_distribution

CARD_VERSION = 1




def _label_meaning(cfg: Any) -> str:
    if getattr(cfg, "label", "applied") == "expert":
        return "angular velocity rad/s the sim expert would command at capture (expert label)"
    return "angular velocity rad/s applied at capture" + (" + each session's latency_shift_ms" if cfg.latency_shift_ms is None
                                                          else f" + {cfg.latency_shift_ms:g} ms" if cfg.latency_shift_ms else "")


def make_card(ds_id: str, digest: str, cfg: Any, sessions: list[dict[str, Any]], edits: dict[str, Any],
              labels: np.ndarray, splits: dict[str, np.ndarray], stats: dict[str, Any], build: dict[str, Any],
              version: str = "") -> dict[str, Any]:  # fmt: skip
    """Assemble the card of a finished build."""
    n = len(labels)
    size = int(cfg.image_size)
    dist = label_distribution(labels, splits)
    dist["all"] = label_distribution(labels, {"all": np.arange(n)})["all"]
    config = {k: v for k, v in cfg.to_dict().items() if k not in ("edits", "workers")}
    return {
        "card_version": CARD_VERSION,
        "id": ds_id,
        "name": cfg.name,
        "hash": digest,
        "hash_algorithm": "sha256 over per-128-row sha256 digests of color+depth, then labels (f4 LE) and splits (i8 LE)",
        "counts": {"total": n, **{k: len(v) for k, v in splits.items()}},
        "label_distribution": dist,
        "sessions": sessions,
        "split": {"mode": cfg.split, "seed": int(cfg.seed), "block_s": float(cfg.block_s), "fractions": list(FRACTIONS)},
        # "auto": each session's own shift, given in its entry of "sessions"
        "latency_shift_ms": "auto" if cfg.latency_shift_ms is None else float(cfg.latency_shift_ms),
        "label": getattr(cfg, "label", "applied"),
        "frames_kept": {"modes": cfg.kept_modes(),
                        "stopped": bool(cfg.include_stopped),
                        "max_rate_hz": getattr(cfg, "max_rate_hz", None)},
        "build_config": config,
        "stats": stats,
        "layout": {
            "color.npy": {"dtype": "uint8", "shape": [n, size, size, 3], "order": "RGB"},
            "depth.npy": {"dtype": "uint16", "shape": [n, size, size], "unit": "mm", "invalid": 0},
            "labels.npy": {"dtype": "float32", "shape": [n], "meaning": _label_meaning(cfg)},
            "splits.npz": {"train": "int64", "val": "int64", "test": "int64"},
            "frames.npz": {"session": "int32 index into sessions", "frame_seq": "int64", "capture_ns": "int64",
                           "frame": "int64 index in the recording"},
        },
        "build": build,
        "created_at": datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z"),
        "software_version": version or software_version(),
    }


def write_card(path: Path, card: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(card, indent=1, sort_keys=False), encoding="utf-8")
    os.replace(tmp, path)


def read_card(path: Path) -> dict[str, Any]:
    """A card from a ``card.json`` file or a dataset folder."""
    path = Path(path)
    if path.is_dir():
        path = path / "card.json"
    try:
        card = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"no dataset card at {path}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not a JSON card: {exc}") from None
    if not isinstance(card, dict):
        raise ValueError(f"{path} is not a dataset card (not a JSON object)")
    for key in ("sessions", "split"):
        if key not in card:
            raise ValueError(f"{path} is not a dataset card (no {key!r})")
    return card
