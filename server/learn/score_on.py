"""Scoring a trained run on another dataset: how well it does on frames it was not built around.

``steerlab eval RUN --on DATASET`` runs the run's best checkpoint, in fp32, over a split of
another dataset (all of it by default), normalized with the statistics of the run's *own*
training data, as the exported model is (a deployed model does not re-normalize to the frames
it meets). It writes ``runs/<id>/scored_on/<dataset id>.json`` and leaves the run's own
``metrics.json`` (its Tables 2 and 3) alone.

The point is to measure where offline accuracy stops carrying over: a run scored on its random
test split sees frames next to its training frames, in layouts it was trained in; scored on the
expert's episodes of the closed-loop suite (held-out layouts), or on the frames its own driving
led to, labelled with the expert's action (``--label expert`` datasets of suite sessions), it
shows how much of the error is unseen layouts and how much is the states its own mistakes reach.
The figures come per world kind too, from the dataset card's sessions.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from server.learn import data as D
from server.learn import metrics as M
from server.learn.device import choose_device
from server.learn.evaluate import best_checkpoint, predict
from server.learn.train import load_checkpoint

SPLITS = ("all", "train", "val", "test")
OUT_DIR = M.SCORED_ON_DIR


def _scores(y: np.ndarray, pred: np.ndarray) -> dict[str, Any]:
    return {**M.regression_metrics(y, pred), "quantized_accuracy": M.quantized_accuracy(y, pred), "n": int(len(y))}


def score_on(run_dir: str | Path, dataset: str | Path, *, split: str = "all", device: str = "auto",
             on_frames: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Score the run's best checkpoint on ``split`` of ``dataset`` (fp32, the run's normalization);
    write and return the result (overall, per world kind, per steering level, the confusion matrix)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, not {split!r}")
    run_dir = Path(run_dir)
    ckpt_path = best_checkpoint(run_dir)
    model, ckpt = load_checkpoint(ckpt_path)
    ds = D.open_dataset(dataset)
    idx = np.arange(len(ds.labels), dtype=np.int64) if split == "all" else np.asarray(ds.splits[split], np.int64)
    if len(idx) == 0:
        raise ValueError(f"dataset {ds.id}'s {split} split is empty")
    dev = choose_device(device, "off")
    model = model.to(dev.device)
    if dev.channels_last:
        import torch

        model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # accepted, missing from the stubs
    done = [0]

    def count(n: int) -> None:
        done[0] += n
        if on_frames is not None:
            on_frames(done[0], len(idx))

    pred, _ = predict(model, ds, idx, dev, batch=5, on_batch=count, stats=ckpt["stats"])
    y = np.asarray(ds.labels[idx], dtype=np.float64)
    own = ckpt["dataset"]
    result: dict[str, Any] = {
        "run": run_dir.name, "arch": ckpt["arch"], "checkpoint": ckpt_path.name, "checkpoint_epoch": ckpt.get("epoch"),
        "trained_on": {"id": own.get("id"), "hash": own.get("hash")},
        "dataset": {"id": ds.id, "hash": ds.hash, "name": ds.card.get("name"), "label": ds.card.get("label"),
                    "split": split, "frames": int(len(idx))},
        "same_dataset": bool(own.get("hash") and own.get("hash") == ds.hash),
        "precision": dev.precision,
        "normalization": "the statistics of the run's own training split (as the exported model normalizes)",
        "scores": _scores(y, pred),
        "by_world": _by_world(ds, idx, y, pred),
        "per_level": M.per_level(y, pred),
        "confusion": {"levels": list(M.LEVELS), "counts": M.confusion_matrix(y, pred)},
    }
    out = run_dir / OUT_DIR
    out.mkdir(exist_ok=True)
    (out / f"{ds.id}.json").write_text(json.dumps(result, indent=1))
    return result


def _by_world(ds: D.DatasetFiles, idx: np.ndarray, y: np.ndarray, pred: np.ndarray) -> dict[str, dict[str, Any]]:
    """The scores per world kind of the frames' sessions (from the card), where the card names worlds."""
    sessions = ds.card.get("sessions")
    frames_file = ds.path / "frames.npz"
    if not isinstance(sessions, list) or not frames_file.exists():
        return {}
    session_of = np.load(frames_file)["session"][idx]
    worlds = np.array([str((s or {}).get("world") or "?") for s in sessions])
    kinds = worlds[session_of]
    return {str(w): _scores(y[kinds == w], pred[kinds == w]) for w in dict.fromkeys(kinds.tolist())}
