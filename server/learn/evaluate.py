"""Evaluating a run's best checkpoint on the test split: the paper's Tables 2 and 3 and more.

Writes ``metrics.json`` (everything), ``metrics.csv`` (one row per input mode) and
``predictions.npz`` (test indices, labels, predictions per mode, gates) into the run folder.

- Table 2: MAE, RMSE, MedAE (rad/s), variance score, and the inference time of one batch of 5
  (median over >= 50 timed runs after warm-up, with the device named).
- Table 3: the same with one modality zeroed *in normalized input space* (see data.ablate).
- Beyond the paper: error per steering level, confusion matrix of quantized predictions,
  quantized accuracy, and NetGated's mean gate weights on the test set.
"""

from __future__ import annotations

import csv
import json
import statistics
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from server.learn import data as D
from server.learn import metrics as M
from server.learn.device import DeviceChoice, choose_device
from server.learn.models import count_params, forward
from server.learn.train import _prepare, load_checkpoint

MODES = ("both", "color", "depth")


def best_checkpoint(run_dir: Path) -> Path:
    for name in ("best.pt", "last.pt"):
        if (run_dir / name).exists():
            return run_dir / name
    raise FileNotFoundError(f"run {run_dir} has no checkpoint (best.pt or last.pt); train it first")


@torch.no_grad()
def predict(model: torch.nn.Module, ds: D.DatasetFiles, idx: np.ndarray, dev: DeviceChoice, batch: int = 5,
            mode: str = "both", on_batch: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Predictions (float64) for the given indices and the gates (N, 2) if the net has them;
    ``on_batch(frames)`` after each batch, for progress."""
    norm = D.Normalizer(ds.stats).to(dev.device)
    preds, gates = [], []
    for b in D.epoch_batches(idx, batch, 0, 0, shuffle=False):
        rgb, depth, _ = _prepare(dev, norm, D.gather(ds, b))
        rgb, depth = D.ablate(rgb, depth, mode)
        with dev.autocast():
            p, g = forward(model, rgb, depth)
        preds.append(p.float().cpu().numpy())
        if g is not None:
            gates.append(g.float().cpu().numpy())
        if on_batch is not None:
            on_batch(len(b))
    return np.concatenate(preds).astype(np.float64), (np.concatenate(gates) if gates else None)


@torch.inference_mode()
def time_inference(model: torch.nn.Module, dev: DeviceChoice, batch: int = 5, image_size: int = 240, runs: int = 50,
                   warmup: int = 10) -> dict[str, Any]:
    """Median / p90 wall time (ms) of one forward pass on a batch of ``batch`` normalized frames."""
    g = torch.Generator().manual_seed(0)
    rgb = torch.randn(batch, 3, image_size, image_size, generator=g).to(dev.device)
    depth = torch.randn(batch, 1, image_size, image_size, generator=g).to(dev.device)
    if dev.channels_last:
        rgb, depth = rgb.contiguous(memory_format=torch.channels_last), depth.contiguous(memory_format=torch.channels_last)
    sync = torch.cuda.synchronize if dev.device.type == "cuda" else (lambda: None)
    times = []
    for i in range(warmup + runs):
        sync()
        t0 = time.perf_counter()
        with dev.autocast():
            forward(model, rgb, depth)
        sync()
        if i >= warmup:
            times.append(1000 * (time.perf_counter() - t0))
    times.sort()
    return {"batch": batch, "runs": runs, "warmup": warmup, "median_ms": statistics.median(times),
            "p90_ms": times[int(0.9 * (len(times) - 1))], "threads": torch.get_num_threads(), **dev.describe()}


def evaluate(run_dir: str | Path, *, dataset: str | Path | None = None, device: str = "auto", amp: str = "auto",
             timing_runs: int = 50, warmup: int = 10, progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Evaluate the run's best checkpoint on its dataset's test split; write and return metrics.
    ``progress(done, total)`` counts test frames predicted (once per input mode), then the timing."""
    run_dir = Path(run_dir)
    ckpt_path = best_checkpoint(run_dir)
    model, ckpt = load_checkpoint(ckpt_path)
    ds = D.open_dataset(dataset or ckpt["dataset"]["path"])
    dev = choose_device(device, amp)
    model = model.to(dev.device)
    if dev.channels_last:
        model = model.to(memory_format=torch.channels_last)
    idx = ds.splits["test"]
    y = np.asarray(ds.labels[idx], dtype=np.float64)
    result: dict[str, Any] = {"run": run_dir.name, "arch": ckpt["arch"], "params": count_params(model),
                              "checkpoint": ckpt_path.name, "checkpoint_epoch": ckpt.get("epoch"),
                              "dataset": {"id": ds.id, "hash": ds.hash, "test_n": int(len(idx))},
                              "dataset_mismatch": bool(ckpt["dataset"].get("hash") and ckpt["dataset"]["hash"] != ds.hash),
                              "ablation_note": "the missing modality is zeroed in normalized input space (= the train-split mean)"}
    store: dict[str, np.ndarray] = {"index": idx, "y_true": y}
    total, done = len(MODES) * len(idx) + 1, [0]

    def on_batch(n: int) -> None:
        done[0] += n
        if progress is not None:
            progress(done[0], total)

    modes: dict[str, Any] = {}
    for mode in MODES:
        pred, gates = predict(model, ds, idx, dev, batch=5, mode=mode, on_batch=on_batch)
        store[f"pred_{mode}"] = pred
        modes[mode] = M.regression_metrics(y, pred)
        if mode == "both":
            modes[mode]["quantized_accuracy"] = M.quantized_accuracy(y, pred)
            result["per_level"] = M.per_level(y, pred)
            result["confusion"] = {"levels": list(M.LEVELS), "counts": M.confusion_matrix(y, pred)}
            if gates is not None:
                store["gates"] = gates
                result["test_gates"] = {"w_rgb": float(gates[:, 0].mean()), "w_depth": float(gates[:, 1].mean())}
    result["modes"] = modes
    result["inference"] = time_inference(model, dev, batch=5, image_size=ds.image_size, runs=timing_runs, warmup=warmup)
    on_batch(1)
    np.savez(run_dir / "predictions.npz", **store)
    (run_dir / "metrics.json").write_text(json.dumps(result, indent=2))
    write_csv(result, run_dir / "metrics.csv")
    return result


CSV_FIELDS = ("run", "arch", "mode", "mae", "rmse", "medae", "variance_score", "n", "inference_median_ms", "device")


def write_csv(result: dict[str, Any], path: Path) -> None:
    """One row per input mode (both / color / depth) of one run's metrics."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(CSV_FIELDS)
        for row in csv_rows(result):
            w.writerow(row)


def csv_rows(result: dict[str, Any]) -> list[list[Any]]:
    rows = []
    for mode, m in result["modes"].items():
        inf = result["inference"]
        rows.append([result["run"], result["arch"], mode, m["mae"], m["rmse"], m["medae"], m["variance_score"], m["n"],
                     inf["median_ms"] if mode == "both" else "", inf["name"] if mode == "both" else ""])
    return rows
