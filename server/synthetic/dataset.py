"""A tiny synthetic dataset in exactly the layout ``steerlab dataset build`` writes, for tests.

The label is a learnable function of the images: a bright vertical bar in the colour image
(and a near obstacle in depth) sits left or right of the centre, and the expert steers away
from it. So a net can overfit it and a metric can tell a trained net from an untrained one.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, cast

import numpy as np

from robot_agent.safety import STEERING_LEVELS

LEVELS = np.asarray(STEERING_LEVELS, np.float32)


def make_synthetic_dataset(path: str | Path, n: int = 40, seed: int = 0, size: int = 240, dataset_id: str | None = None) -> Path:
    """Write a dataset of ``n`` frames to ``path`` (the dataset's own folder) and return it.

    Files: color.npy uint8 (n,size,size,3), depth.npy uint16 (n,size,size) mm with 0 = invalid,
    labels.npy float32 (n,), splits.npz (train/val/test int64, 60/20/20), stats.json over the
    train split in raw units, card.json with id and a content hash.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    level_idx = rng.integers(0, len(LEVELS), size=n)
    labels = LEVELS[level_idx]
    color = rng.integers(0, 60, size=(n, size, size, 3), dtype=np.uint8)
    depth = rng.integers(2500, 4000, size=(n, size, size)).astype(np.uint16)
    cols = np.arange(size)
    for i in range(n):
        # bar position: label -0.3 (steer right) <- obstacle on the left, and vice versa
        centre = int(size / 2 + (labels[i] / 0.3) * size * 0.35)
        bar = np.abs(cols - centre) < size // 16
        color[i][:, bar] = (220, 180, 40)
        depth[i][:, bar] = 600
    depth[:, :4, :4] = 0  # a patch of invalid pixels, as real cameras have
    perm = rng.permutation(n)
    n_train, n_val = int(round(0.6 * n)), int(round(0.2 * n))
    splits = {
        "train": np.sort(perm[:n_train]).astype(np.int64),
        "val": np.sort(perm[n_train : n_train + n_val]).astype(np.int64),
        "test": np.sort(perm[n_train + n_val :]).astype(np.int64),
    }
    np.save(path / "color.npy", color)
    np.save(path / "depth.npy", depth)
    np.save(path / "labels.npy", labels)
    np.savez(path / "splits.npz", **cast(dict[str, Any], splits))
    tr = splits["train"]
    c = color[tr].reshape(-1, 3).astype(np.float64)
    d = depth[tr].astype(np.float64)
    stats = {
        "rgb_mean": c.mean(0).tolist(),
        "rgb_std": c.std(0).tolist(),
        "depth_mean": float(d.mean()),
        "depth_std": float(d.std()),
    }
    (path / "stats.json").write_text(json.dumps(stats))
    h = hashlib.sha256()
    for name in ("color.npy", "depth.npy", "labels.npy", "splits.npz"):
        h.update((path / name).read_bytes())
    card = {
        "id": dataset_id or path.name,
        "hash": h.hexdigest(),
        "counts": {k: int(len(v)) for k, v in splits.items()},
        "synthetic": True,
        "seed": seed,
    }
    (path / "card.json").write_text(json.dumps(card))
    return path


def subset_dataset(src: str | Path, dst: str | Path, n_train: int, n_val: int, n_test: int = 0) -> Path:
    """A dataset in ``dst`` of ``src``'s first ``n_train`` train, ``n_val`` val and ``n_test`` test frames.

    The statistics are ``src``'s (so the normalization is the full dataset's); the card's id names
    the subset and its hash is empty (it is not a built dataset). For short real runs in benchmarks.
    """
    from server.learn import data as D

    ds = D.open_dataset(src)
    parts = [np.sort(ds.splits[k][:n]) for k, n in (("train", n_train), ("val", n_val), ("test", n_test))]
    rows = np.concatenate(parts)
    dst = Path(dst)
    dst.mkdir(parents=True)
    np.save(dst / "color.npy", np.ascontiguousarray(ds.color[rows]))
    np.save(dst / "depth.npy", np.ascontiguousarray(ds.depth[rows]))
    np.save(dst / "labels.npy", np.ascontiguousarray(ds.labels[rows]))
    bounds = np.cumsum([0] + [len(p) for p in parts])
    split_rows: dict[str, Any] = {k: np.arange(bounds[i], bounds[i + 1]) for i, k in enumerate(("train", "val", "test"))}
    np.savez(dst / "splits.npz", **split_rows)
    (dst / "stats.json").write_text(json.dumps(ds.stats))
    (dst / "card.json").write_text(json.dumps({"id": f"{ds.id}-subset-{n_train}-{n_val}-{n_test}", "hash": ""}))
    return dst


def make_evaluated_run(run_dir: str | Path, arch: str = "netconemb", epochs: int = 6, n_test: int = 132, seed: int = 0,
                       scoring: int = 1) -> Path:
    """Write a synthetic, already evaluated run folder (no torch): config, progress.jsonl with
    ``epochs`` epochs, predictions.npz of ``n_test`` quantized labels with noisy predictions,
    and metrics.json computed by :mod:`server.learn.metrics`, as evaluation lays them out.
    ``scoring=1``: the layout of an older steerlab (no R², normalized zeroing only);
    ``scoring=2``: today's (VS = R², fp32, both zeroing spaces, forward and end-to-end timing).
    For tests and screenshots of reports; the card says ``synthetic``."""
    from server.learn import metrics as M

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    cfg = {"model": arch, "preset": "tiny", "epochs": epochs, "lr": 1e-3, "seed": seed, "dataset_id": "synthetic", "synthetic": True}
    (run_dir / "config.json").write_text(json.dumps(cfg))
    with open(run_dir / "progress.jsonl", "w", encoding="utf-8") as f:
        for e in range(epochs):
            ev = {"type": "epoch", "epoch": e, "train_loss": 0.02 * 0.7**e, "val_loss": 0.025 * 0.75**e, "best": True}
            if arch == "netgated":
                ev["gates"] = [0.5 + 0.03 * e, 0.5 - 0.03 * e]
            f.write(json.dumps(ev) + "\n")
    y = LEVELS[rng.integers(0, len(LEVELS), size=n_test)].astype(np.float64)
    preds = {m: y + rng.normal(0, s, size=n_test) for m, s in (("both", 0.03), ("color", 0.06), ("depth", 0.08))}
    named: dict[str, Any] = {f"pred_{k}": v for k, v in preds.items()}
    np.savez(run_dir / "predictions.npz", index=np.arange(n_test), y_true=y, **named)
    modes = {k: M.regression_metrics(y, v) for k, v in preds.items()}
    modes["both"]["quantized_accuracy"] = M.quantized_accuracy(y, preds["both"])
    metrics = {"run": run_dir.name, "arch": arch, "dataset": {"id": "synthetic", "test_n": n_test}, "modes": modes,
               "per_level": M.per_level(y, preds["both"]),
               "confusion": {"levels": list(STEERING_LEVELS), "counts": M.confusion_matrix(y, preds["both"])},
               "inference": {"median_ms": 1.0, "runs": 1, "name": "synthetic", "amp": "off"},
               "ablation_note": "synthetic predictions"}
    if scoring >= 2:
        _current_scoring(run_dir, metrics, y, rng)
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return run_dir


def _current_scoring(run_dir: Path, metrics: dict[str, Any], y: np.ndarray, rng: np.random.Generator) -> None:
    """Turn ``metrics`` into scoring version 2's layout, with raw-space zeroing (a larger,
    biased error) beside normalized, and add its predictions to predictions.npz."""
    from server.learn import metrics as M

    with np.load(run_dir / "predictions.npz") as z:
        preds = {k: z[k] for k in z.files}
    for mode, (bias, s) in (("color", (0.05, 0.12)), ("depth", (-0.08, 0.15))):
        preds[f"pred_{mode}_normalized"] = preds[f"pred_{mode}"]
        preds[f"pred_{mode}_raw"] = y + bias + rng.normal(0, s, size=len(y))
    np.savez(run_dir / "predictions.npz", **preds)

    def scored(p: np.ndarray) -> dict[str, Any]:
        return {**M.regression_metrics(y, p), "precision": "fp32"}

    metrics["modes"] = {"both": {**scored(preds["pred_both"]), "quantized_accuracy": metrics["modes"]["both"]["quantized_accuracy"]},
                        "color": scored(preds["pred_color"]), "depth": scored(preds["pred_depth"])}
    notes = {"normalized": "synthetic predictions, zeroed in normalized input space", "raw": "synthetic predictions, zeroed in raw input space"}
    metrics["ablation"] = {space: {"note": note, **{m: scored(preds[f"pred_{m}_{space}"]) for m in ("color", "depth")}}
                           for space, note in notes.items()}
    timing = {"mean_ms": 1.0, "median_ms": 1.0, "p90_ms": 1.1}
    metrics.update({
        "scoring": {"version": M.SCORING_VERSION, "vs": "VS = R^2 (synthetic)", "explained_variance": "1 - Var(y - y_hat) / Var(y)"},
        "precision": "fp32", "precision_note": "Tables 2 and 3 computed in fp32 on synthetic data",
        "ablation_space": "normalized", "ablation_note": notes["normalized"],
        "inference": {"batch": 5, "runs": 1, "warmup": 0, "precision": "fp32", "name": "synthetic",
                      "forward": {**timing, "includes": "synthetic"}, "end_to_end": {**timing, "includes": "synthetic"}}})
