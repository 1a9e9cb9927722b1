"""Training one run: Huber loss, Adam, best-validation checkpoint, resume, cancel, early stop, DDP.

A run lives in ``<data>/runs/<run_id>/``:

- ``config.json``     the :class:`TrainConfig` (written once, by whoever creates the run);
- ``progress.jsonl``  one JSON object per line: ``start``, ``step``, ``epoch``, ``end`` events;
- ``last.pt``         model + optimizer + position, rewritten each epoch and on cancel (resume);
- ``best.pt``         model of the best validation loss so far (what eval and export use);
- ``train_summary.json`` at the end.

Under ``torchrun`` (WORLD_SIZE > 1) the same function runs DistributedDataParallel: each rank
takes a strided share of every epoch's permutation, gradients are averaged by DDP, validation
sums are all-reduced, and only rank 0 writes files.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any, Callable, TypedDict, cast

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F

from server.learn import data as D
from server.learn.augment import augment_batch, step_generator
from server.learn.config import TrainConfig
from server.learn.device import DeviceChoice, choose_device
from server.learn.host_memory import reuse_freed_memory
from server.learn.models import build_model, config_dict, count_params, forward, make_config

CHECKPOINT_FORMAT = 1


class _RunPosition(TypedDict):
    epoch: int
    step_in_epoch: int
    global_step: int
    best_val: float
    best_epoch: int
    bad_epochs: int
    history: list[dict[str, Any]]


class RunState(_RunPosition, total=False):
    """A run's position, saved as ``state`` in last.pt; mid-epoch it also carries the epoch's partial loss."""

    epoch_loss_sum: float
    epoch_n: int


class ProgressLog:
    """Appends events to progress.jsonl (rank 0 only) and forwards them to a callback."""

    def __init__(self, path: Path | None, callback: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.path, self.callback = path, callback
        self._f = open(path, "a", encoding="utf-8") if path is not None else None

    def emit(self, event: dict[str, Any]) -> None:
        event = {"t": round(time.time(), 3), **event}
        if self._f is not None:
            self._f.write(json.dumps(event) + "\n")
            self._f.flush()
        if self.callback is not None:
            self.callback(event)

    def close(self) -> None:
        if self._f is not None:
            self._f.close()


class CheckpointWriteError(OSError):
    """A checkpoint could not be written (typically a full disk); the previous one is kept."""


def _atomic_save(obj: Any, path: Path) -> None:
    """Write ``obj`` to ``path`` through a temporary file and a rename, so that a reader (or a
    resume) never sees half a checkpoint. If the write fails, the partial file is removed and the
    error names the file, the space left on its disk and how to go on; ``path`` keeps its last
    complete version."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        torch.save(obj, tmp)
    except (OSError, RuntimeError) as exc:  # torch's zip writer reports a short write as RuntimeError
        tmp.unlink(missing_ok=True)
        free_mb = shutil.disk_usage(path.parent).free / 1e6
        raise CheckpointWriteError(
            f"could not write {path} ({free_mb:,.0f} MB free on its disk): {str(exc).strip()[:200]}. "
            f"The previous checkpoint is kept; free some space (steerlab dataset delete) and continue with "
            f"steerlab train --resume {path.parent.name}") from exc
    os.replace(tmp, path)


def model_checkpoint(model: torch.nn.Module, cfg: TrainConfig, ds: D.DatasetFiles, extra: dict[str, Any]) -> dict[str, Any]:
    """What eval/export need to rebuild the model and its input normalization."""
    return {
        "format": CHECKPOINT_FORMAT,
        "arch": cfg.model,
        "config": config_dict(model),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "stats": ds.stats,
        "dataset": {"id": ds.id, "hash": ds.hash, "path": str(ds.path)},
        "train_config": cfg.to_dict(),
        **extra,
    }


def load_checkpoint(path: str | Path) -> tuple[torch.nn.Module, dict[str, Any]]:
    """Rebuild the model of a checkpoint (eval mode, CPU) and return it with the checkpoint dict."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    model = build_model(ckpt["arch"], ckpt["config"])
    model.load_state_dict(ckpt["state_dict"])
    model.eval()
    return model, ckpt


def grad_scaler(dev: DeviceChoice) -> torch.amp.GradScaler:
    """A gradient scaler, enabled only when autocast computes in fp16 (whose gradients underflow
    without loss scaling); with fp32 or bf16 it is disabled and passes everything through unchanged."""
    enabled = dev.amp_dtype == torch.float16
    if not hasattr(torch.amp, "GradScaler"):  # torch < 2.3: the CUDA-only class
        return torch.cuda.amp.GradScaler(enabled=enabled and dev.device.type == "cuda")
    return torch.amp.GradScaler(dev.device.type, enabled=enabled)


def _dist_info() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    return rank, world


def _prepare(dev: DeviceChoice, norm: D.Normalizer, batch: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    rgb, depth, y = (t.to(dev.device, non_blocking=True) for t in batch)
    rgb, depth = norm(rgb, depth)
    if dev.channels_last:
        rgb = rgb.contiguous(memory_format=torch.channels_last)
        depth = depth.contiguous(memory_format=torch.channels_last)
    return rgb, depth, y


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig, dev: DeviceChoice) -> torch.optim.Optimizer:
    """Adam over all parameters, with the fused kernel where the device has one.

    The fused Adam kernel updates all parameters in one pass: NetConEmb's update touches 84M
    parameters (x4 tensors) per step, which on CPU is a large share of the step time.
    """
    return torch.optim.Adam(model.parameters(), lr=cfg.lr, fused=dev.device.type in ("cpu", "cuda"))


def compiled(net: torch.nn.Module, cfg: TrainConfig) -> torch.nn.Module:
    """``net`` through ``torch.compile`` when the run asks for it (``cfg.compile``), else ``net`` itself.

    Opt-in because compiled kernels may round differently from eager ones. Only the module that
    runs the step is compiled; checkpoints always hold the plain model's state_dict, so a run can
    be resumed with or without compile.
    """
    return cast(torch.nn.Module, torch.compile(net)) if cfg.compile else net  # compiling a Module gives a Module


def train_step(net: torch.nn.Module, opt: torch.optim.Optimizer, dev: DeviceChoice, cfg: TrainConfig, rgb: torch.Tensor,
               depth: torch.Tensor, y: torch.Tensor, scaler: torch.amp.GradScaler | None = None) -> torch.Tensor:
    """One optimizer step on a prepared batch; returns the (unsynchronized) Huber loss.

    This is the step ``train`` runs and ``bench/bench_train.py`` times. ``scaler`` (see
    :func:`grad_scaler`) scales the loss under fp16 autocast; disabled or None, it changes nothing.
    """
    with dev.autocast():
        pred, _ = forward(net, rgb, depth)
    loss = F.huber_loss(pred.float(), y, delta=cfg.huber_delta)
    opt.zero_grad(set_to_none=True)
    if scaler is None:
        loss.backward()  # type: ignore[no-untyped-call]  # unannotated in torch
        opt.step()
        return loss
    scaler.scale(loss).backward()  # type: ignore[no-untyped-call]  # a pass-through unless autocast runs in fp16
    scaler.step(opt)
    scaler.update()
    return loss


@torch.no_grad()
def validate(model: torch.nn.Module, ds: D.DatasetFiles, norm: D.Normalizer, dev: DeviceChoice, cfg: TrainConfig,
             rank: int = 0, world: int = 1) -> tuple[float, list[float] | None]:
    """Mean Huber loss over the val split and, for NetGated, the mean gate weights (w_rgb, w_depth)."""
    model.eval()
    idx = ds.splits["val"][rank::world]
    sums = torch.zeros(4, dtype=torch.float64)  # loss sum, count, gate rgb sum, gate depth sum
    for b in D.epoch_batches(idx, cfg.batch_val, cfg.seed, 0, shuffle=False):
        rgb, depth, y = _prepare(dev, norm, D.gather(ds, b))
        with dev.autocast():
            pred, gates = forward(model, rgb, depth)
        loss = F.huber_loss(pred.float(), y, delta=cfg.huber_delta, reduction="sum")
        sums[0] += loss.item()
        sums[1] += len(b)
        if gates is not None:
            sums[2:] += gates.float().sum(0).double().cpu()
    if world > 1:
        dist.all_reduce(sums)
    model.train()
    n = max(sums[1].item(), 1.0)
    is_gated = cfg.model == "netgated"
    return sums[0].item() / n, ([sums[2].item() / n, sums[3].item() / n] if is_gated else None)


def keeps_host_memory(dev: DeviceChoice) -> bool:
    """Whether a run on ``dev`` keeps freed host memory for reuse (:mod:`server.learn.host_memory`).

    On for every CPU run: fresh gradient and activation buffers were re-faulted by the kernel every
    step. Under bf16 that was about 15 % of a step (bench/bench_train.py, ``bf16`` against
    ``bf16-mmap``); in fp32 (``--amp off``, the reproduction) keeping the memory ran 1.63x the
    samples/s for NetConEmb and 1.28x for NetGated (``fp32+keepmem`` against ``fp32``). Only where
    tensors live changes: the tiny nets' weights come out bit-equal with and without it
    (tests/test_train_bf16.py).
    """
    return dev.device.type == "cpu"


def train(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = True, on_event: Callable[[dict[str, Any]], None] | None = None,
          should_stop: Callable[[], bool] | None = None) -> dict[str, Any]:
    """Train (or continue) the run in ``run_dir``; return the summary (also train_summary.json).

    ``should_stop`` is polled after every step (the worker's SIGTERM flag); stopping saves
    ``last.pt`` at the exact step so that a later call with ``resume=True`` carries on.
    """
    dev = choose_device(cfg.device, cfg.amp)
    with reuse_freed_memory(keeps_host_memory(dev)):
        return _train(cfg, Path(run_dir), dev, resume, on_event, should_stop)


def _train(cfg: TrainConfig, run_dir: Path, dev: DeviceChoice, resume: bool, on_event: Callable[[dict[str, Any]], None] | None,
           should_stop: Callable[[], bool] | None) -> dict[str, Any]:
    """The body of :func:`train`, on the device chosen there."""
    rank, world = _dist_info()
    distributed = world > 1
    if distributed:
        if dev.device.type == "cuda":
            dev.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(dev.device)
        if not dist.is_initialized():
            dist.init_process_group("nccl" if dev.device.type == "cuda" else "gloo")
    is_main = rank == 0
    if is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        if not (run_dir / "config.json").exists():
            (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    log = ProgressLog(run_dir / "progress.jsonl" if is_main else None, on_event if is_main else None)

    ds = D.open_dataset(cfg.dataset)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    mcfg = make_config(cfg.model, cfg.preset, image_size=ds.image_size, **cfg.model_overrides)
    model = build_model(cfg.model, mcfg).to(dev.device)
    if dev.channels_last:
        model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # accepted, missing from the stubs
    norm = D.Normalizer(ds.stats).to(dev.device)
    opt = make_optimizer(model, cfg, dev)
    scaler = grad_scaler(dev)

    state: RunState = {"epoch": 0, "step_in_epoch": 0, "global_step": 0, "best_val": math.inf, "best_epoch": -1, "bad_epochs": 0, "history": []}
    last = run_dir / "last.pt"
    if resume and last.exists():
        ckpt = torch.load(last, map_location="cpu", weights_only=False)
        model.load_state_dict(ckpt["state_dict"])
        opt.load_state_dict(ckpt["optimizer"])
        if scaler.is_enabled() and ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        state.update(ckpt["state"])
    elif cfg.init_from:
        # Warm start (DAgger's next iteration): the parent's weights, a fresh optimizer and epoch count.
        parent = torch.load(cfg.init_from, map_location="cpu", weights_only=False)
        if parent.get("arch", cfg.model) != cfg.model:
            raise ValueError(f"cannot warm-start a {cfg.model} from a {parent.get('arch')} checkpoint ({cfg.init_from})")
        model.load_state_dict(parent["state_dict"])
    net = compiled(torch.nn.parallel.DistributedDataParallel(model) if distributed else model, cfg)

    # batch_train is the global batch: each of the world ranks takes batch_train / world of it, so
    # N processes step through the same samples per step as one process does.
    per_rank = max(1, cfg.batch_train // world)
    steps_per_epoch = len(D.epoch_batches(ds.splits["train"], per_rank, cfg.seed, 0, True, rank, world))
    total_steps = cfg.epochs * steps_per_epoch
    log.emit({"type": "start", "run_dir": str(run_dir), "resumed_at": state["global_step"], "epochs": cfg.epochs,
              "steps_per_epoch": steps_per_epoch, "params": count_params(model), "world_size": world, **dev.describe(),
              "dataset": {"id": ds.id, "hash": ds.hash, "counts": {k: len(v) for k, v in ds.splits.items()}}})

    def save_last() -> None:
        if is_main:
            ck = model_checkpoint(model, cfg, ds, {"state": state})
            ck["optimizer"] = opt.state_dict()
            if scaler.is_enabled():
                ck["scaler"] = scaler.state_dict()
            _atomic_save(ck, last)

    status = "done"
    ema_step = None  # seconds per step (data + compute), smoothed
    t_run = time.perf_counter()
    stopping = False
    epochs_here = 0
    net.train()
    while state["epoch"] < cfg.epochs and not stopping:
        epoch = state["epoch"]
        batches = D.epoch_batches(ds.splits["train"], per_rank, cfg.seed, epoch, True, rank, world)
        # a run resumed mid-epoch carries the epoch's partial loss sum over
        loss_sum, n_seen = state.get("epoch_loss_sum", 0.0), state.get("epoch_n", 0)
        data_s, comp_s = 0.0, 0.0
        t0 = time.perf_counter()
        for batch in D.iterate(ds, batches[state["step_in_epoch"]:], cfg.num_workers):
            if cfg.augment:
                batch = augment_batch(*batch, cfg.augment, step_generator(cfg.seed + rank, epoch, state["step_in_epoch"]))
            t1 = time.perf_counter()
            rgb, depth, y = _prepare(dev, norm, batch)
            lv = train_step(net, opt, dev, cfg, rgb, depth, y, scaler).item()  # synchronizes, so the timing below is real
            t2 = time.perf_counter()
            data_s += t1 - t0
            comp_s += t2 - t1
            step_time = t2 - t0
            ema_step = step_time if ema_step is None else 0.9 * ema_step + 0.1 * step_time
            loss_sum += lv * len(y)
            n_seen += len(y)
            state["step_in_epoch"] += 1
            state["global_step"] += 1
            state["epoch_loss_sum"], state["epoch_n"] = loss_sum, n_seen
            if is_main and state["global_step"] % max(cfg.log_every, 1) == 0:
                remaining = total_steps - (epoch * steps_per_epoch + state["step_in_epoch"])
                log.emit({"type": "step", "epoch": epoch, "step": state["global_step"], "loss": lv,
                          "samples_per_s": len(y) * world / max(ema_step, 1e-9), "data_ms": 1000 * (t1 - t0),
                          "step_ms": 1000 * (t2 - t1), "eta_s": remaining * ema_step})
            stop_now = bool(should_stop and should_stop()) or (cfg.max_steps and state["global_step"] >= cfg.max_steps)
            if distributed:
                flag = torch.tensor([1.0 if stop_now else 0.0])
                dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                stop_now = flag.item() > 0
            if stop_now:
                stopping = True
                status = "cancelled" if (should_stop and should_stop()) else "stopped"
                break
            t0 = time.perf_counter()
        if stopping:
            save_last()
            break
        val_loss, gates = validate(model, ds, norm, dev, cfg, rank, world)
        train_loss = loss_sum / max(n_seen, 1)
        if world > 1:
            tl = torch.tensor([loss_sum, float(n_seen)], dtype=torch.float64)
            dist.all_reduce(tl)
            train_loss = tl[0].item() / max(tl[1].item(), 1.0)
        improved = val_loss < state["best_val"]
        if improved:
            state["best_val"], state["best_epoch"], state["bad_epochs"] = val_loss, epoch, 0
        else:
            state["bad_epochs"] += 1
        rec = {"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss, "gates": gates, "best": improved,
               "data_s": data_s, "compute_s": comp_s, "data_fraction": data_s / max(data_s + comp_s, 1e-9)}
        state["history"].append(rec)
        state["epoch"], state["step_in_epoch"], state["epoch_loss_sum"], state["epoch_n"] = epoch + 1, 0, 0.0, 0
        if is_main and improved:
            _atomic_save(model_checkpoint(model, cfg, ds, {"epoch": epoch, "val_loss": val_loss}), run_dir / "best.pt")
        save_last()
        epochs_here += 1
        log.emit({"type": "epoch", **rec, "elapsed_s": time.perf_counter() - t_run,
                  "eta_s": (cfg.epochs - epoch - 1) * (time.perf_counter() - t_run) / epochs_here})
        if cfg.patience and state["bad_epochs"] >= cfg.patience:
            status = "early_stopped"
            break

    summary = {"status": status, "epochs_done": state["epoch"], "global_step": state["global_step"],
               "best_val_loss": state["best_val"] if math.isfinite(state["best_val"]) else None,
               "best_epoch": state["best_epoch"], "params": count_params(model), "device": dev.describe(),
               "world_size": world, "dataset": {"id": ds.id, "hash": ds.hash}}
    if is_main:
        (run_dir / "train_summary.json").write_text(json.dumps(summary, indent=2))
    log.emit({"type": "end", **summary})
    log.close()
    if distributed:
        dist.barrier()
    return summary
