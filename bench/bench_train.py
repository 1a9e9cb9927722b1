"""Training throughput of the full-size nets in the product's training path, and a convergence check.

Throughput (default): every variant runs ``server.learn.train.train_step`` (the step ``steerlab
train`` runs) on batches of 10 gathered from a memory-mapped dataset and normalized by
``train._prepare``, so the data pipeline is in the figure. Variants take turns in this process so
that other load hits them alike; medians reported:

- ``naive``         fp32, NCHW, ``torch.optim.Adam`` defaults (the reference point of earlier figures);
- ``fp32``          the product's default (``--amp off``): channels_last, fused Adam, freed host memory
                    kept for reuse (server.learn.host_memory, train.keeps_host_memory);
- ``fp32-mmap``     the same with glibc malloc's defaults: ``--amp off`` as it was before fp32 runs kept
                    host memory, the same-run baseline of that lever;
- ``bf16``          the product with ``--amp bf16`` (``auto`` picks it on a CPU with AVX-512 BF16 / AMX): bf16
                    autocast on the convolutions, FC layers fp32 (models.fc_region), channels_last, fused Adam,
                    freed host memory kept for reuse (server.learn.host_memory, train.keeps_host_memory);
- ``bf16-mmap``     the same with glibc malloc's defaults (large blocks mapped and unmapped every step):
                    ``--amp bf16`` as it was before host memory was kept, the same-run baseline of that lever;
- ``bf16+compile``  ``bf16`` with ``compile=True`` (torch.compile; its one-off compile time is
                    reported apart). Only with ``--compile``.

Experiments, not product options, timed only when named in ``--variants``:
``bf16+fc-autocast`` (autocast reaches the FC layers
too: bf16 matmuls on AMX, weights cast from the fp32 masters on every step), ``bf16+1thread``
(``bf16`` on one torch thread).

Variants take turns in blocks (malloc's mode is process-wide; see ``interleaved``).

    python bench/bench_train.py                                  # both nets, 6 timed steps each
    python bench/bench_train.py --nets netgated --steps 4 --compile
    python bench/bench_train.py --steps 4 --variants bf16-mmap,bf16,bf16+fc-autocast,bf16+1thread

Convergence (``--converge DATASET``): short real runs through ``server.learn.train.train`` on the
first ``--subset`` train and ``--subset // 4`` val frames of a built dataset (copied to a temporary
dataset), fp32 against bf16 (and bf16+compile with ``--compile``), each for ``--seeds`` seeds; the
fp32 seed-to-seed spread of the best validation loss is the noise the others are judged against.

    python bench/bench_train.py --converge <data>/datasets/<id> --nets netgated --subset 300 --epochs 2
    python bench/bench_train.py --converge <dataset> --preset tiny --subset 300 --epochs 10 --seeds 3   # minutes, not hours

``--preset tiny`` runs the nets' small preset (the same topology with narrow layers) instead of the
full size: a check that a path trains and compiles, in seconds, not a throughput figure.

Prints one JSON object with the load average before and after.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from collections.abc import Callable
from typing import Any
from unittest import mock

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from server.learn import data as D, host_memory, models  # noqa: E402
from server.learn.config import TrainConfig  # noqa: E402
from server.learn.device import DeviceChoice, choose_device  # noqa: E402
from server.synthetic.dataset import make_synthetic_dataset, subset_dataset  # noqa: E402
from server.learn.models import build_model, count_params, make_config  # noqa: E402
from server.learn.train import _prepare, compiled, make_optimizer, train, train_step  # noqa: E402

BATCH = 10


class Variant:
    """One training configuration of the product path: model, optimizer, device choice, config, and
    whether host memory is kept for reuse (``keep_memory``, see server.learn.host_memory)."""

    def __init__(self, arch: str, ds: D.DatasetFiles, dev: DeviceChoice, cfg: TrainConfig, naive: bool = False,
                 keep_memory: bool = False, threads: int = 0, fc_autocast: bool = False) -> None:
        self.keep_memory, self.threads, self.fc_autocast = keep_memory, threads, fc_autocast
        torch.manual_seed(0)
        self.model = build_model(arch, make_config(arch, cfg.preset, image_size=ds.image_size))
        if dev.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr) if naive else make_optimizer(self.model, cfg, dev)
        self.net = compiled(self.model, cfg)
        self.ds, self.dev, self.cfg = ds, dev, cfg
        self.norm = D.Normalizer(ds.stats)
        self.batches = D.epoch_batches(ds.splits["train"], BATCH, 0, 0, shuffle=True)
        self.i = 0

    def enter(self) -> None:
        """Put the process's malloc in this variant's mode (process-wide, so set before each block of steps)."""
        libc = host_memory.glibc()
        if libc is not None:
            (host_memory.keep_freed_memory if self.keep_memory else host_memory.release_freed_memory)(libc)
        torch.set_num_threads(self.threads or DEFAULT_THREADS)

    def step(self) -> float:
        b = self.batches[self.i % len(self.batches)]
        self.i += 1
        # an experiment, not a product option: autocast reaches the FC layers too (models.fc_region bypassed)
        fc = mock.patch.object(models, "fc_region", lambda x: contextlib.nullcontext()) if self.fc_autocast else contextlib.nullcontext()
        t0 = time.perf_counter()
        with fc:
            rgb, depth, y = _prepare(self.dev, self.norm, D.gather(self.ds, b))
            train_step(self.net, self.opt, self.dev, self.cfg, rgb, depth, y).item()
        return time.perf_counter() - t0


VARIANTS = ("naive", "fp32-mmap", "fp32", "bf16-mmap", "bf16")
EXPERIMENTS = ("bf16+fc-autocast", "bf16+1thread")
DEFAULT_THREADS = torch.get_num_threads()


def variants_for(arch: str, ds: D.DatasetFiles, with_compile: bool, preset: str = "paper",
                 names: tuple[str, ...] = VARIANTS) -> dict[str, Variant]:
    """The variants named (see the module docstring), plus bf16+compile with ``with_compile``."""
    base = TrainConfig(dataset=str(ds.path), model=arch, preset=preset, lr=1e-4, amp="off")
    bf16 = dataclasses.replace(base, amp="bf16")
    cpu_fp32 = choose_device("cpu", "off")
    cpu_bf16 = choose_device("cpu", "bf16")
    make: dict[str, Callable[[], Variant]] = {
        "naive": lambda: Variant(arch, ds, dataclasses.replace(cpu_fp32, channels_last=False), base, naive=True),
        "fp32-mmap": lambda: Variant(arch, ds, cpu_fp32, base),
        "fp32": lambda: Variant(arch, ds, cpu_fp32, base, keep_memory=True),
        "bf16-mmap": lambda: Variant(arch, ds, cpu_bf16, bf16),
        "bf16": lambda: Variant(arch, ds, cpu_bf16, bf16, keep_memory=True),
        "bf16+fc-autocast": lambda: Variant(arch, ds, cpu_bf16, bf16, keep_memory=True, fc_autocast=True),
        "bf16+1thread": lambda: Variant(arch, ds, cpu_bf16, bf16, keep_memory=True, threads=1),
    }
    out = {k: make[k]() for k in names}
    if with_compile:
        out["bf16+compile"] = Variant(arch, ds, cpu_bf16, dataclasses.replace(bf16, compile=True), keep_memory=True)
    return out


def interleaved(variants: dict[str, Variant], runs: int, block: int = 2) -> tuple[dict[str, float], dict[str, float]]:
    """(median seconds per step, seconds of the first step) of each variant, in round-robin blocks.

    Each block sets the variant's malloc mode, runs one untimed step (which settles the heap after
    the previous variant's mode), then ``block`` timed steps; blocks repeat until each variant has
    ``runs`` timed steps. The very first step of each variant (compile, first touch) is reported apart.
    """
    times: dict[str, list[float]] = {k: [] for k in variants}
    first: dict[str, float] = {}
    while min(len(v) for v in times.values()) < runs:
        for k, v in variants.items():
            v.enter()
            dt = v.step()
            first.setdefault(k, dt)
            for _ in range(min(block, runs - len(times[k]))):
                times[k].append(v.step())
    libc = host_memory.glibc()
    if libc is not None:
        host_memory.release_freed_memory(libc)
    return {k: statistics.median(v) for k, v in times.items()}, first


def bench_throughput(arch: str, ds: D.DatasetFiles, steps: int, with_compile: bool, preset: str = "paper",
                     names: tuple[str, ...] = VARIANTS) -> dict[str, Any]:
    vs = variants_for(arch, ds, with_compile, preset, names)
    med, warm = interleaved(vs, steps)
    ref = {k: med[k] for k in ("naive", "fp32-mmap", "fp32", "bf16-mmap") if k in med}
    return {"params": count_params(next(iter(vs.values())).model), "steps": steps, "batch": BATCH,
            "samples_per_s": {k: round(BATCH / t, 2) for k, t in med.items()},
            **{f"speedup_vs_{r}": {k: round(rt / t, 2) for k, t in med.items()} for r, rt in ref.items()},
            "first_step_s": {k: round(t, 1) for k, t in warm.items()}}


def bench_converge(arch: str, src: Path, subset: int, epochs: int, seeds: int, with_compile: bool,
                   preset: str = "paper") -> dict[str, Any]:
    amps = {"fp32": ("off", False), "bf16": ("bf16", False)}
    if with_compile:
        amps["bf16+compile"] = ("bf16", True)
    with tempfile.TemporaryDirectory(prefix="bench-converge-") as tmp:
        ds_path = subset_dataset(src, Path(tmp) / "ds", subset, max(1, subset // 4))
        runs: dict[str, list[dict[str, Any]]] = {k: [] for k in amps}
        for seed in range(seeds):
            for name, (amp, comp) in amps.items():
                cfg = TrainConfig(dataset=str(ds_path), model=arch, preset=preset, epochs=epochs, lr=1e-4, seed=seed, amp=amp,
                                  compile=comp, device="cpu", log_every=1000)
                t0 = time.perf_counter()
                summary = train(cfg, Path(tmp) / f"{name}-{seed}", resume=False)
                ck = torch.load(Path(tmp) / f"{name}-{seed}" / "last.pt", map_location="cpu", weights_only=False)
                runs[name].append({"seed": seed, "best_val_loss": summary["best_val_loss"], "wall_s": round(time.perf_counter() - t0, 1),
                                   "steps": summary["global_step"],
                                   "val_loss_per_epoch": [round(h["val_loss"], 6) for h in ck["state"]["history"]]})
    best = {k: [r["best_val_loss"] for r in v] for k, v in runs.items()}
    fp32 = best["fp32"]
    noise = (max(fp32) - min(fp32)) if len(fp32) > 1 else None
    out: dict[str, Any] = {"dataset": str(src), "preset": preset, "train_frames": subset, "val_frames": max(1, subset // 4), "epochs": epochs,
                           "seeds": seeds, "runs": runs, "fp32_seed_spread": noise}
    out["mean_best_val_loss"] = {k: statistics.fmean(v) for k, v in best.items()}
    out["delta_vs_fp32"] = {k: statistics.fmean(v) - statistics.fmean(fp32) for k, v in best.items() if k != "fp32"}
    if noise is not None:
        out["within_noise"] = {k: abs(d) <= noise for k, d in out["delta_vs_fp32"].items()}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nets", default="netconemb,netgated")
    ap.add_argument("--steps", type=int, default=6, help="timed steps per variant")
    ap.add_argument("--compile", action="store_true", help="add the torch.compile variant")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"throughput variants to time, of {','.join(VARIANTS + EXPERIMENTS)}")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    ap.add_argument("--converge", type=Path, default=None, metavar="DATASET", help="short real runs on this dataset instead")
    ap.add_argument("--subset", type=int, default=300)
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--preset", default="paper", choices=["paper", "tiny"], help="model size (tiny: a quick check, not a figure)")
    a = ap.parse_args()
    unknown = set(a.variants.split(",")) - set(VARIANTS + EXPERIMENTS)
    if unknown:
        ap.error(f"unknown --variants {','.join(sorted(unknown))}; choose from {','.join(VARIANTS + EXPERIMENTS)}")
    if a.threads:
        torch.set_num_threads(a.threads)
    result: dict[str, Any] = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "loadavg_before": os.getloadavg(),
                              "device": choose_device("cpu").describe(), "threads": torch.get_num_threads(),
                              "torch": torch.__version__, "nets": {}}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-train-") as tmp:
        ds = None if a.converge else D.open_dataset(make_synthetic_dataset(Path(tmp) / "ds", n=60, seed=0))
        for arch in a.nets.split(","):
            if a.converge:
                result["nets"][arch] = bench_converge(arch, a.converge, a.subset, a.epochs, a.seeds, a.compile, a.preset)
            else:
                result["nets"][arch] = bench_throughput(arch, ds, a.steps, a.compile, a.preset, tuple(a.variants.split(",")))
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    result["loadavg_after"] = os.getloadavg()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
