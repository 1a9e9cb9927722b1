"""Evaluating a run's best checkpoint on the test split: the paper's Tables 2 and 3 and more.

Writes ``metrics.json`` (everything), ``metrics.csv`` (one row per input mode and ablation space)
and ``predictions.npz`` (test indices, labels, predictions per mode, gates) into the run folder.

- Table 2: MAE, RMSE, MedAE (rad/s), VS = R^2 (the paper's "variance score", scikit-learn's
  ``r2_score``) and, as its own column, explained variance. Computed in fp32 from the checkpoint's
  fp32 weights (the weights export writes), with TF32 off on CUDA; bf16/fp16 autocast only when
  asked (``amp``), and metrics.json names the precision.
- Inference time of one batch of 5, mean and median over >= 100 timed runs after warm-up, in two
  variants: ``forward`` (inputs already normalized and on the device) and ``end_to_end`` (raw
  uint8 RGB and uint16 depth in mm on the host, cast, copied to the device, normalized, forward,
  omega copied back: what a deployed model pays). Its precision (``timing_amp``) is named.
- Table 3: the same with one modality zeroed, by default in normalized input space (= the
  train-split mean); ``ablation_spaces`` adds raw-space zeroing (black image, depth 0 = invalid).
- Beyond the paper: error per steering level, confusion matrix of quantized predictions,
  quantized accuracy, and NetGated's mean gate weights on the test set.
"""

from __future__ import annotations

import csv
import json
import statistics
import time
from pathlib import Path
from typing import Any, Callable, Sequence, cast

import numpy as np
import torch

from server.learn import data as D
from server.learn import metrics as M
from server.learn.device import DeviceChoice, choose_device, strict_fp32
from server.learn.models import count_params, forward
from server.learn.train import _prepare, load_checkpoint

MODES = ("both", "color", "depth")
TIMING_BATCH = 5  # Table 2's inference time: one batch of 5 test frames
ABLATION_NOTES = {
    "normalized": "the missing modality is zeroed in normalized input space (= the train-split mean image)",
    "raw": "the missing modality is zeroed in raw input space (black RGB image; depth 0 mm = invalid everywhere)",
}
TIMING_INCLUDES = {
    "forward": "forward pass only: inputs already normalized and on the device; no host-device copies",
    "end_to_end": "raw uint8 RGB + uint16 depth (mm) on the host -> float32 cast -> copy to the device -> normalization "
                  "-> forward -> omega copied back to the host",
}


def best_checkpoint(run_dir: Path) -> Path:
    for name in ("best.pt", "last.pt"):
        if (run_dir / name).exists():
            return run_dir / name
    raise FileNotFoundError(f"run {run_dir} has no checkpoint (best.pt or last.pt); train it first")


@torch.no_grad()
def predict(model: torch.nn.Module, ds: D.DatasetFiles, idx: np.ndarray, dev: DeviceChoice, batch: int = 5,
            mode: str = "both", space: str = "normalized", on_batch: Callable[[int], None] | None = None,
            stats: dict[str, Any] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Predictions (float64) for the given indices and the gates (N, 2) if the net has them.

    ``mode`` zeroes a modality (see data.ablate) in ``space``: "normalized" (after the
    Normalizer) or "raw" (the camera values before it). ``on_batch(n)`` is told the frames of
    each batch once they are predicted. ``stats`` normalizes with other statistics than the
    dataset's own (a run's training statistics, to score it on another dataset).
    """
    if space not in D.ABLATION_SPACES:
        raise ValueError(f"ablation space must be one of {D.ABLATION_SPACES}, not {space!r}")
    norm = D.Normalizer(stats if stats is not None else ds.stats).to(dev.device)
    preds, gates = [], []
    with strict_fp32():
        for b in D.epoch_batches(idx, batch, 0, 0, shuffle=False):
            raw_rgb, raw_depth, y = D.gather(ds, b)
            if space == "raw":
                raw_rgb, raw_depth = D.ablate(raw_rgb, raw_depth, mode)
            rgb, depth, _ = _prepare(dev, norm, (raw_rgb, raw_depth, y))
            if space == "normalized":
                rgb, depth = D.ablate(rgb, depth, mode)
            with dev.autocast():
                p, g = forward(model, rgb, depth)
            preds.append(p.float().cpu().numpy())
            if g is not None:
                gates.append(g.float().cpu().numpy())
            if on_batch is not None:
                on_batch(len(b))
    return np.concatenate(preds).astype(np.float64), (np.concatenate(gates) if gates else None)


def _timed(fn: Callable[[], None], dev: DeviceChoice, runs: int, warmup: int,
           on_call: Callable[[], None] | None = None) -> dict[str, float]:
    """Mean / median / p90 wall time (ms) of ``fn`` over ``runs`` calls after ``warmup`` untimed ones
    (``on_call`` after each call, outside the timing)."""
    sync: Callable[[], None] = torch.cuda.synchronize if dev.device.type == "cuda" else (lambda: None)
    times = []
    for i in range(warmup + runs):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        if i >= warmup:
            times.append(1000 * (time.perf_counter() - t0))
        if on_call is not None:
            on_call()
    times.sort()
    return {"mean_ms": statistics.fmean(times), "median_ms": statistics.median(times), "p90_ms": times[int(0.9 * (len(times) - 1))]}


@torch.inference_mode()
def time_inference(model: torch.nn.Module, dev: DeviceChoice, frames: tuple[np.ndarray, np.ndarray], stats: dict[str, Any],
                   runs: int = 100, warmup: int = 10, on_batch: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Wall time of one batch (``frames``: raw uint8 RGB (B,H,W,3), uint16 depth mm (B,H,W)), two variants.

    ``forward``: the model alone on inputs normalized and moved to the device beforehand.
    ``end_to_end``: from the raw host arrays to omega on the host (see TIMING_INCLUDES).
    ``on_batch(B)`` is told after every call, warm-up included.
    """
    if runs < 1 or warmup < 0:
        raise ValueError("timing needs runs >= 1 and warmup >= 0")
    rgb_np, depth_np = frames
    norm = D.Normalizer(stats).to(dev.device)

    def to_device(rgb_host: np.ndarray, depth_host: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        rgb = torch.from_numpy(rgb_host).to(dev.device, non_blocking=False)
        depth = torch.from_numpy(depth_host.astype(np.float32)).to(dev.device, non_blocking=False)
        rgb, depth = norm(rgb, depth)
        if dev.channels_last:
            rgb, depth = rgb.contiguous(memory_format=torch.channels_last), depth.contiguous(memory_format=torch.channels_last)
        return rgb, depth

    rgb_dev, depth_dev = to_device(rgb_np, depth_np)

    def forward_only() -> None:
        with dev.autocast():
            forward(model, rgb_dev, depth_dev)

    def end_to_end() -> None:
        rgb, depth = to_device(rgb_np, depth_np)
        with dev.autocast():
            pred, _ = forward(model, rgb, depth)
        pred.float().cpu().numpy()

    call = None if on_batch is None else (lambda: on_batch(int(rgb_np.shape[0])))
    with strict_fp32():
        fwd = _timed(forward_only, dev, runs, warmup, call)
        e2e = _timed(end_to_end, dev, runs, warmup, call)
    return {"batch": int(rgb_np.shape[0]), "runs": runs, "warmup": warmup, "precision": dev.precision,
            "forward": {**fwd, "includes": TIMING_INCLUDES["forward"]},
            "end_to_end": {**e2e, "includes": TIMING_INCLUDES["end_to_end"]},
            "threads": torch.get_num_threads(), **dev.describe()}


def timing_frames(ds: D.DatasetFiles, idx: np.ndarray, batch: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """``batch`` raw test frames (repeated if the split is smaller), as the camera gives them."""
    pick = np.sort(np.resize(idx, batch))
    return np.ascontiguousarray(ds.color[pick]), np.ascontiguousarray(ds.depth[pick])


def _spaces(ablation_spaces: Sequence[str]) -> tuple[str, ...]:
    spaces = tuple(dict.fromkeys(ablation_spaces))
    if not spaces or any(s not in D.ABLATION_SPACES for s in spaces):
        raise ValueError(f"ablation spaces must be a non-empty subset of {D.ABLATION_SPACES}, not {list(ablation_spaces)}")
    return spaces


def evaluate(run_dir: str | Path, *, dataset: str | Path | None = None, device: str = "auto", amp: str = "off",
             timing_amp: str = "off", timing_runs: int = 100, warmup: int = 10,
             ablation_spaces: Sequence[str] = ("normalized",), on_phase: Callable[[str], None] | None = None,
             on_frames: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Evaluate the run's best checkpoint on its dataset's test split; write and return metrics.

    ``amp`` is the precision of Tables 2 and 3 ("off" = fp32, the default; "bf16" / "fp16" /
    "auto" autocast on request); ``timing_amp`` that of the inference timing. The first of
    ``ablation_spaces`` fills ``modes`` (color / depth); every space is in ``ablation``.
    ``on_phase`` is told each step ("test: both", "test: color, normalized", ..., "timing");
    ``on_frames(done, total)`` counts frames through the model over all of them: the test split
    once per input mode and ablation space, then the timing's batches (warm-up included).
    """
    spaces = _spaces(ablation_spaces)
    phase = on_phase or (lambda _: None)
    run_dir = Path(run_dir)
    ckpt_path = best_checkpoint(run_dir)
    model, ckpt = load_checkpoint(ckpt_path)
    ds_path = dataset or ckpt["dataset"].get("path")
    if not ds_path:
        raise FileNotFoundError(f"run {run_dir.name}'s checkpoint names no dataset (it was not trained on one), so it has no test "
                                f"split; drive it in the simulator instead: steerlab eval {run_dir.name} --closed-loop")
    ds = D.open_dataset(ds_path)
    dev = choose_device(device, amp)
    timing_dev = choose_device(str(dev.device), timing_amp)
    model = model.to(dev.device)
    if dev.channels_last:
        model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # accepted, missing from the stubs
    idx = ds.splits["test"]
    y = np.asarray(ds.labels[idx], dtype=np.float64)
    total = len(idx) * (1 + 2 * len(spaces)) + 2 * (warmup + timing_runs) * TIMING_BATCH
    done = [0]

    def count(n: int) -> None:
        done[0] += n
        if on_frames is not None:
            on_frames(done[0], total)

    result: dict[str, Any] = {
        "run": run_dir.name, "arch": ckpt["arch"], "params": count_params(model),
        "checkpoint": ckpt_path.name, "checkpoint_epoch": ckpt.get("epoch"),
        "dataset": {"id": ds.id, "hash": ds.hash, "test_n": int(len(idx))},
        "dataset_mismatch": bool(ckpt["dataset"].get("hash") and ckpt["dataset"]["hash"] != ds.hash),
        "scoring": {"version": M.SCORING_VERSION,
                    "vs": "VS = R^2 = 1 - sum((y - y_hat)^2) / sum((y - mean y)^2) (scikit-learn r2_score)",
                    "explained_variance": "1 - Var(y - y_hat) / Var(y) (scikit-learn explained_variance_score), blind to bias"},
        "precision": dev.precision,
        "precision_note": (f"Tables 2 and 3 computed in {dev.precision} on {dev.name} from {ckpt_path.name}'s fp32 weights"
                           + (", TF32 off" if dev.device.type == "cuda" and dev.amp_dtype is None else "")),
        "ablation_space": spaces[0], "ablation_note": ABLATION_NOTES[spaces[0]],
    }
    store: dict[str, np.ndarray] = {"index": idx, "y_true": y}

    def scored(pred: np.ndarray) -> dict[str, Any]:
        return {**M.regression_metrics(y, pred), "precision": dev.precision}

    phase(f"test: both inputs, {len(idx)} frames, {dev.precision} on {dev.name}")
    pred, gates = predict(model, ds, idx, dev, batch=5, mode="both", on_batch=count)
    store["pred_both"] = pred
    modes: dict[str, Any] = {"both": {**scored(pred), "quantized_accuracy": M.quantized_accuracy(y, pred)}}
    result["per_level"] = M.per_level(y, pred)
    result["confusion"] = {"levels": list(M.LEVELS), "counts": M.confusion_matrix(y, pred)}
    if gates is not None:
        store["gates"] = gates
        result["test_gates"] = {"w_rgb": float(gates[:, 0].mean()), "w_depth": float(gates[:, 1].mean())}
    ablation: dict[str, Any] = {}
    for space in spaces:
        ablation[space] = {"note": ABLATION_NOTES[space]}
        for mode in ("color", "depth"):
            phase(f"test: {mode} only, zeroed in {space} space")
            p, _ = predict(model, ds, idx, dev, batch=5, mode=mode, space=space, on_batch=count)
            store[f"pred_{mode}_{space}"] = p
            ablation[space][mode] = scored(p)
            if space == spaces[0]:
                store[f"pred_{mode}"] = p
                modes[mode] = ablation[space][mode]
    result["modes"] = modes
    result["ablation"] = ablation
    phase(f"timing: {timing_runs} batch-5 runs after {warmup} warm-up, {timing_dev.precision}, forward and end-to-end")
    result["inference"] = time_inference(model, timing_dev, timing_frames(ds, idx, TIMING_BATCH), ds.stats, runs=timing_runs,
                                         warmup=warmup, on_batch=count)
    np.savez(run_dir / "predictions.npz", **cast(dict[str, Any], store))
    (run_dir / "metrics.json").write_text(json.dumps(result, indent=2))
    write_csv(result, run_dir / "metrics.csv")
    return result


CSV_FIELDS = ("run", "arch", "mode", "ablation_space", "mae", "rmse", "medae", "vs_r2", "explained_variance", "n", "precision",
              "inference_mean_ms", "inference_median_ms", "end_to_end_mean_ms", "end_to_end_median_ms", "timing_precision",
              "timing_runs", "device")


def write_csv(result: dict[str, Any], path: Path) -> None:
    """One row per input mode (both, then color / depth per ablation space) of one run's metrics."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(CSV_FIELDS)
        for row in csv_rows(result):
            w.writerow(row)


def csv_rows(result: dict[str, Any]) -> list[list[Any]]:
    inf = result["inference"]
    timing = [inf["forward"]["mean_ms"], inf["forward"]["median_ms"], inf["end_to_end"]["mean_ms"], inf["end_to_end"]["median_ms"],
              inf["precision"], inf["runs"], inf["name"]]
    rows = []
    entries = [("both", "", result["modes"]["both"])]
    entries += [(mode, space, block[mode]) for space, block in result["ablation"].items() for mode in ("color", "depth")]
    for mode, space, m in entries:
        rows.append([result["run"], result["arch"], mode, space, *(m[k] for k in M.METRIC_KEYS), m["n"], m["precision"],
                     *(timing if mode == "both" else [""] * len(timing))])
    return rows
