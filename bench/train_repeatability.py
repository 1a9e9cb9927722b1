"""How repeatable a CPU training step of a real run is, with and without freed host memory kept.

From a run's ``last.pt`` (weights and Adam state), the same ``--steps`` batches of its train split
are trained four times in this process: malloc's defaults, host memory kept
(:mod:`server.learn.host_memory`), then each again. Prints one JSON object: per pass the median
step time, and the largest weight difference between passes of the same mode and between the
modes, beside how far the weights moved over the steps. Equal weights across modes show that
keeping memory changes no number; differences between passes of the same mode are the run-to-run
variation of the CPU kernels themselves, which any comparison has to be read against.

    python bench/train_repeatability.py --run $STEERLAB_DATA_DIR/runs/gated-random --steps 12
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from server.learn import data as D, host_memory  # noqa: E402
from server.learn.config import TrainConfig  # noqa: E402
from server.learn.device import choose_device  # noqa: E402
from server.learn.models import build_model, make_config  # noqa: E402
from server.learn.train import _prepare, make_optimizer, train_step  # noqa: E402


def max_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    """The largest absolute difference between two state dicts' floating-point tensors."""
    return max(float((a[k] - b[k]).abs().max()) for k in a if a[k].is_floating_point())


def one_pass(cfg: TrainConfig, ckpt: dict, batches: list, keep: bool) -> tuple[dict[str, torch.Tensor], float]:
    """Train ``batches`` from the checkpoint in one malloc mode; the weights after and the median step (s)."""
    libc = host_memory.glibc()
    if libc is not None:
        (host_memory.keep_freed_memory if keep else host_memory.release_freed_memory)(libc)
    dev = choose_device("cpu", cfg.amp)
    ds = D.open_dataset(cfg.dataset)
    norm = D.Normalizer(ds.stats).to(dev.device)
    model = build_model(cfg.model, make_config(cfg.model, cfg.preset, image_size=ds.image_size, **cfg.model_overrides))
    if dev.channels_last:
        model = model.to(memory_format=torch.channels_last)
    opt = make_optimizer(model, cfg, dev)
    model.load_state_dict(ckpt["state_dict"])
    opt.load_state_dict(ckpt["optimizer"])
    model.train()
    times = []
    for b in batches:
        rgb, depth, y = _prepare(dev, norm, D.gather(ds, b))
        t0 = time.perf_counter()
        train_step(model, opt, dev, cfg, rgb, depth, y).item()
        times.append(time.perf_counter() - t0)
    return {k: v.clone() for k, v in model.state_dict().items()}, statistics.median(times[2:] or times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, required=True, help="a run folder with last.pt and config.json")
    ap.add_argument("--steps", type=int, default=12)
    a = ap.parse_args()
    cfg = TrainConfig.from_dict(json.loads((a.run / "config.json").read_text()))
    ckpt = torch.load(a.run / "last.pt", map_location="cpu", weights_only=False)
    ds = D.open_dataset(cfg.dataset)
    epoch = int(ckpt.get("state", {}).get("epoch", 0))
    batches = D.epoch_batches(ds.splits["train"], cfg.batch_train, cfg.seed, epoch, True, 0, 1)[: a.steps]
    load = os.getloadavg()
    passes: list[tuple[bool, dict[str, torch.Tensor], float]] = []
    for keep in (False, True, False, True):
        weights, step_s = one_pass(cfg, ckpt, batches, keep)
        passes.append((keep, weights, step_s))
    libc = host_memory.glibc()
    if libc is not None:
        host_memory.release_freed_memory(libc)
    (_, w_a, _), (_, w_b, _), (_, w_c, _), (_, w_d, _) = passes
    print(json.dumps({
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "loadavg_before": load, "loadavg_after": os.getloadavg(),
        "run": str(a.run), "amp": cfg.amp, "steps": a.steps, "from_epoch": epoch,
        "step_ms": [{"keep_memory": k, "median_ms": round(s * 1e3, 1)} for k, _, s in passes],
        "weights_moved_max": max_diff(w_a, {k: v for k, v in ckpt["state_dict"].items()}),
        "same_mode_max_diff": {"malloc_defaults": max_diff(w_a, w_c), "memory_kept": max_diff(w_b, w_d)},
        "across_modes_max_diff": [max_diff(w_a, w_b), max_diff(w_c, w_d)],
        "bit_equal": {"malloc_defaults": all(torch.equal(w_a[k], w_c[k]) for k in w_a),
                      "memory_kept": all(torch.equal(w_b[k], w_d[k]) for k in w_b),
                      "across_modes": all(torch.equal(w_a[k], w_b[k]) for k in w_a)},
    }, indent=2))


if __name__ == "__main__":
    main()
