"""Training throughput and inference latency of the full-size nets, optimized vs a naive baseline.

Baseline: fp32, eager, NCHW, ``torch.optim.Adam`` defaults. Optimized (what steerlab uses):
bf16 autocast on the convolutions where the CPU has native bf16 (AVX-512 BF16 / AMX; the memory-bound
FC layers stay fp32, see models.fc_region), channels_last, fused Adam;
for inference also ONNX Runtime (fp32) on the exported graph. Baseline and optimized
iterations are interleaved (A, B, A, B, ...) so that load from other processes hits both alike;
medians are reported. Prints one JSON object.

    python bench/bench_train.py                 # both nets, a few minutes on 2 cores
    python bench/bench_train.py --nets netgated --train-steps 4 --infer-runs 10
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from server.learn.device import choose_device  # noqa: E402
from server.learn.models import build_model, count_params, forward  # noqa: E402


def batch(n: int, channels_last: bool, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    rgb, depth = torch.randn(n, 3, 240, 240, generator=g), torch.randn(n, 1, 240, 240, generator=g)
    y = (torch.rand(n, generator=g) - 0.5) * 0.6
    if channels_last:
        rgb, depth = rgb.contiguous(memory_format=torch.channels_last), depth.contiguous(memory_format=torch.channels_last)
    return rgb, depth, y


class Trainer:
    """One configuration of a training step (model, optimizer, precision, layout)."""

    def __init__(self, arch: str, amp: torch.dtype | None, channels_last: bool, fused: bool) -> None:
        torch.manual_seed(0)
        self.model = build_model(arch)
        if channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=1e-4, **({"fused": True} if fused else {}))
        self.amp, self.data = amp, batch(10, channels_last)

    def step(self) -> float:
        rgb, depth, y = self.data
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=self.amp or torch.float32, enabled=self.amp is not None):
            pred, _ = forward(self.model, rgb, depth)
        loss = F.huber_loss(pred.float(), y)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return time.perf_counter() - t0


def interleaved(fns: dict[str, callable], runs: int, warmup: int) -> dict[str, float]:
    """Median seconds per call of each fn, calling them round-robin."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for i in range(warmup + runs):
        for k, fn in fns.items():
            dt = fn()
            if i >= warmup:
                times[k].append(dt)
    return {k: statistics.median(v) for k, v in times.items()}


def timed(fn: callable) -> callable:
    def run() -> float:
        t0 = time.perf_counter()
        fn()
        return time.perf_counter() - t0
    return run


def bench_train(arch: str, steps: int, amp: torch.dtype | None) -> dict[str, object]:
    base = Trainer(arch, None, False, False)
    opt = Trainer(arch, amp, True, True)
    med = interleaved({"baseline": base.step, "optimized": opt.step}, steps, warmup=1)
    del base, opt
    return {"baseline_samples_per_s": 10 / med["baseline"], "optimized_samples_per_s": 10 / med["optimized"],
            "speedup": med["baseline"] / med["optimized"], "steps": steps}


def bench_infer(arch: str, runs: int, amp: torch.dtype | None, onnx: bool) -> dict[str, object]:
    torch.manual_seed(0)
    model = build_model(arch).eval()
    model_cl = build_model(arch).eval().to(memory_format=torch.channels_last)
    model_cl.load_state_dict(model.state_dict())
    out: dict[str, object] = {}
    sess = None
    if onnx:
        import onnxruntime as ort

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "m.onnx"
            r, d, _ = batch(1, False)
            names = ["omega", "gates"] if arch == "netgated" else ["omega"]
            torch.onnx.export(model, (r, d), str(path), input_names=["rgb", "depth"], output_names=names, opset_version=17,
                              dynamic_axes={k: {0: "n"} for k in ["rgb", "depth", *names]}, dynamo=False)
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = torch.get_num_threads()
            sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    for n in (1, 5):
        r, d, _ = batch(n, False)
        rc, dc, _ = batch(n, True)
        fns = {}
        with torch.inference_mode():
            fns["baseline"] = timed(lambda r=r, d=d: model(r, d))

            def optimized(rc: torch.Tensor = rc, dc: torch.Tensor = dc) -> None:
                with torch.autocast("cpu", dtype=amp or torch.float32, enabled=amp is not None):
                    model_cl(rc, dc)

            fns["optimized_torch"] = timed(optimized)
            if sess is not None:
                feed = {"rgb": r.numpy(), "depth": d.numpy()}
                fns["onnxruntime"] = timed(lambda feed=feed: sess.run(None, feed))
            med = interleaved(fns, runs, warmup=3)
        out[f"batch{n}"] = {f"{k}_ms": 1000 * v for k, v in med.items()}
        best = min(v for k, v in med.items() if k != "baseline")
        out[f"batch{n}"]["speedup_best"] = med["baseline"] / best
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nets", default="netconemb,netgated")
    ap.add_argument("--train-steps", type=int, default=6)
    ap.add_argument("--infer-runs", type=int, default=20)
    ap.add_argument("--no-onnx", action="store_true")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    dev = choose_device("cpu")
    result: dict[str, object] = {"device": dev.describe(), "threads": torch.get_num_threads(), "torch": torch.__version__,
                                 "baseline": "fp32 eager NCHW, Adam default",
                                 "optimized": f"{dev.describe()['amp']} autocast on the convolutions (FC layers fp32), channels_last, "
                                              "fused Adam; ONNX Runtime fp32 for inference",
                                 "nets": {}}
    t0 = time.perf_counter()
    for arch in a.nets.split(","):
        entry: dict[str, object] = {"params": count_params(build_model(arch))}
        entry["train"] = bench_train(arch, a.train_steps, dev.amp_dtype)
        entry["inference"] = bench_infer(arch, a.infer_runs, dev.amp_dtype, not a.no_onnx)
        result["nets"][arch] = entry  # type: ignore[index]
    result["wall_s"] = time.perf_counter() - t0
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
