"""Inference of the full-size nets on ONNX Runtime and OpenVINO: precision variants against fp32, and a roofline.

Each net is exported exactly as ``steerlab export`` does (uint8 / mm inputs, normalization in
the graph; random weights, which do not change the arithmetic), then ``server.learn.quantize``
writes the int8 fully-connected variant. Variants, timed in turns (A, B, C, ...) in this process
so that other load hits them alike; medians reported:

- ``fp32``            the deployed fp32 ``model.onnx`` (the baseline);
- ``int8-fc``         ``model_int8fc.onnx``;
- ``openvino-f32``    ``model.onnx`` on OpenVINO's CPU plugin, latency hint, fp32;
- ``openvino-bf16``   the exported ``openvino-bf16`` variant: ``model.onnx`` on OpenVINO with its
                      bf16 precision hint (convolutions and FC layers in bf16 on AMX);
- ``*-par``           the same file with the two branches run concurrently (ONNX Runtime's
                      parallel executor, 2 inter-op threads x 1 intra-op thread);
- ``torch-bf16conv-int8fc``  a candidate, not exported: eager torch with the convolutions in bf16
                      (oneDNN's AMX kernels where the CPU has them; ONNX Runtime has no bf16
                      convolution on x86) and torch's dynamic int8 FC layers (fbgemm);
- ``torch-bf16-jit``  a candidate, not exported: the whole net under bf16 autocast, channels_last,
                      traced and ``torch.jit.freeze``-d (oneDNN fusions).

``--variants`` picks some (fp32 is always timed: it is the baseline). OpenVINO variants are
skipped, and listed as such, where OpenVINO is not installed.

Roofline: per net, the FLOPs and the bytes a forward must move (weights once per batch, plus
each layer's input and output activations; 4 bytes each in fp32, FC weights 1 byte in int8-fc,
everything 2 bytes in bf16), the machine's memory bandwidth (numpy copy of 256 MB, read + write
counted) and matmul throughput (torch 2048^3 on ``--threads`` threads, fp32 and bf16: the bf16
variants are held to the bf16 ceiling), each the best of probes taken before every net and at
the end, and per variant the roofline bound max(FLOPs / throughput, bytes / bandwidth) over the
measured time, i.e. the fraction of the machine's limit reached. Prints one JSON object, load
average included.

    python bench/bench_infer.py                       # both nets, batch 1 and 5, about 3 minutes
    python bench/bench_infer.py --nets netgated --runs 10 --variants openvino-bf16,int8-fc

Accuracy (``--accuracy DATASET``): for each net, a short real fp32 run (``server.learn.train.train``)
on the first ``--subset`` train, ``--subset // 4`` val and ``--subset // 2`` test frames of a built
dataset, then the real export step; prints the model card's ``variants`` (precision, test MAE of
each ONNX file, the int8 variant's MAE delta and whether it is deployable).

    python bench/bench_infer.py --accuracy <data>/datasets/<id> --subset 300 --epochs 2
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from server.learn import quantize as Q  # noqa: E402
from server.learn.models import build_model, count_params  # noqa: E402

PAPER_BATCH5_MS = {"netconemb": 34.5, "netgated": 41.5}
GOAL_BATCH5_MS = {"netconemb": 34.5, "netgated": 20.0}
STATS = {"rgb_mean": [100.0, 100.0, 100.0], "rgb_std": [50.0, 50.0, 50.0], "depth_mean": 2000.0, "depth_std": 1000.0}


def forward_cost(model: torch.nn.Module, batch: int, fc_weight_bytes: int = 4, value_bytes: int = 4) -> dict[str, float]:
    """FLOPs and bytes of one forward on ``batch`` frames (multiply-add = 2 FLOPs).

    Activations and convolution weights take ``value_bytes`` each (4 in fp32, 2 in bf16), FC
    weights ``fc_weight_bytes``. Found with forward hooks on every Conv2d / Linear / MaxPool2d,
    so it follows the model's real shapes.
    """
    flops, act_bytes, conv_w, fc_w = 0.0, 0.0, 0.0, 0.0

    def hook(mod: torch.nn.Module, inp: tuple[torch.Tensor, ...], out: torch.Tensor) -> None:
        nonlocal flops, act_bytes, conv_w, fc_w
        x = inp[0]
        act_bytes += value_bytes * (x.numel() + out.numel())
        if isinstance(mod, torch.nn.Conv2d):
            k = mod.kernel_size[0] * mod.kernel_size[1] * mod.in_channels // mod.groups
            flops += 2.0 * out.numel() * k
            conv_w += value_bytes * mod.weight.numel()
        elif isinstance(mod, torch.nn.Linear):
            flops += 2.0 * x.shape[0] * mod.in_features * mod.out_features
            fc_w += fc_weight_bytes * mod.weight.numel() + 4 * mod.bias.numel()

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear, torch.nn.MaxPool2d))]
    with torch.inference_mode():
        model(torch.zeros(batch, 3, 240, 240), torch.zeros(batch, 1, 240, 240))
    for h in handles:
        h.remove()
    return {"gflop": flops / 1e9, "weight_mb": (conv_w + fc_w) / 1e6, "fc_weight_mb": fc_w / 1e6,
            "activation_mb": act_bytes / 1e6, "bytes_mb": (conv_w + fc_w + act_bytes) / 1e6}


def memory_bandwidth_gbs(mb: int = 256, runs: int = 5) -> float:
    """Best of ``runs`` numpy copies of ``mb`` MB (read + write), GB/s."""
    src = np.ones(mb * 1024 * 1024 // 8)
    dst = np.empty_like(src)
    best = min(_timed(lambda: np.copyto(dst, src)) for _ in range(runs))
    return 2 * src.nbytes / best / 1e9


def matmul_gflops(threads: int, n: int = 2048, runs: int = 3, dtype: torch.dtype = torch.float32) -> float:
    """Best of ``runs`` ``n x n`` matmuls in ``dtype`` on ``threads`` torch threads, GFLOP/s."""
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    torch.mm(a, b)
    best = min(_timed(lambda: torch.mm(a, b)) for _ in range(runs))
    return 2 * n ** 3 / best / 1e9


def _timed(fn: Any) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def export_variants(arch: str, folder: Path) -> dict[str, Path]:
    """fp32 and int8-FC ONNX files of a fresh full-size ``arch``, as the export step writes them."""
    from server.learn.model_export import OPSET, Deployable, example_inputs

    torch.manual_seed(0)
    wrapper = Deployable(build_model(arch), STATS).eval()
    names = ["omega", "gates"] if arch == "netgated" else ["omega"]
    fp32 = folder / f"{arch}.onnx"
    with torch.no_grad():
        torch.onnx.export(wrapper, example_inputs(2), str(fp32), input_names=["rgb", "depth"], output_names=names,
                          dynamic_axes={k: {0: "n"} for k in ["rgb", "depth", *names]}, opset_version=OPSET, dynamo=False)
    int8 = folder / f"{arch}_int8fc.onnx"
    Q.quantize_fc(fp32, int8)
    return {"fp32": fp32, "int8-fc": int8}


class TorchRunner:
    """Eager torch with bf16 convolutions (channels_last) and dynamic int8 FC layers, behind ``run(None, feed)``."""

    def __init__(self, arch: str, threads: int) -> None:
        import warnings

        from server.learn.model_export import Deployable

        torch.set_num_threads(threads)
        torch.manual_seed(0)
        model = build_model(arch).eval().to(memory_format=torch.channels_last)
        model.rgb_branch.bfloat16()
        model.depth_branch.bfloat16()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = torch.ao.quantization.quantize_dynamic(model, {torch.nn.Linear}, dtype=torch.qint8)
        self.wrapper = Deployable(model, STATS).eval()

    def run(self, _names: Any, feed: dict[str, np.ndarray]) -> Any:
        w = self.wrapper
        with torch.inference_mode():
            rgb, depth = torch.from_numpy(feed["rgb"]), torch.from_numpy(feed["depth"])
            x_rgb = ((rgb.permute(0, 3, 1, 2).float() - w.norm.rgb_mean) / w.norm.rgb_std).contiguous(memory_format=torch.channels_last)
            x_depth = ((depth.unsqueeze(1) - w.norm.depth_mean) / w.norm.depth_std).contiguous(memory_format=torch.channels_last)
            return w.model(x_rgb.bfloat16(), x_depth.bfloat16())


class TorchJitBf16Runner:
    """The whole net under bf16 autocast, channels_last, traced and frozen (oneDNN fusions), behind ``run(None, feed)``."""

    def __init__(self, arch: str, threads: int) -> None:
        import warnings

        from server.learn.model_export import Deployable, example_inputs

        torch.set_num_threads(threads)
        torch.manual_seed(0)
        wrapper = Deployable(build_model(arch), STATS).eval().to(memory_format=torch.channels_last)
        for p in wrapper.parameters():
            p.requires_grad_(False)
        torch._C._jit_set_autocast_mode(False)  # autocast's casts are traced into the graph instead
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.module = torch.jit.freeze(torch.jit.trace(wrapper, example_inputs(5)))

    def run(self, _names: Any, feed: dict[str, np.ndarray]) -> Any:
        with torch.inference_mode():
            return self.module(torch.from_numpy(feed["rgb"]), torch.from_numpy(feed["depth"]))


def parallel_session(path: Path) -> Any:
    """The two branches concurrently: ONNX Runtime's parallel executor, 2 inter-op x 1 intra-op thread."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.execution_mode = ort.ExecutionMode.ORT_PARALLEL
    opts.inter_op_num_threads, opts.intra_op_num_threads = 2, 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


ALL_VARIANTS = ("fp32", "int8-fc", "openvino-f32", "openvino-bf16", "fp32-par", "int8-fc-par", "torch-bf16conv-int8fc", "torch-bf16-jit")
BF16 = ("openvino-bf16", "torch-bf16-jit")


def make_session(name: str, arch: str, files: dict[str, Path], threads: int) -> Any:
    """The runner of variant ``name`` (see the module doc), behind ``run(None, feed)``."""
    from robot_agent.runtimes import OpenVinoSession

    if name in ("fp32", "int8-fc"):
        return Q.session(files[name], threads)
    if name.startswith("openvino-"):
        return OpenVinoSession(files["fp32"], name.split("-", 1)[1], threads)
    if name.endswith("-par"):
        return parallel_session(files[name.removesuffix("-par")])
    return TorchRunner(arch, threads) if name == "torch-bf16conv-int8fc" else TorchJitBf16Runner(arch, threads)


def cost_key(name: str) -> str:
    """Which forward cost (bytes per value) a variant is held to."""
    return "bf16" if name in BF16 else ("int8-fc" if name.startswith("int8-fc") or name == "torch-bf16conv-int8fc" else "fp32")


def bench_net(arch: str, runs: int, threads: int, batches: list[int], variants: list[str]) -> dict[str, Any]:
    from robot_agent.runtimes import has_openvino

    model = build_model(arch).eval()
    out: dict[str, Any] = {"params": count_params(model), "paper_batch5_ms": PAPER_BATCH5_MS[arch],
                           "goal_batch5_ms": GOAL_BATCH5_MS[arch]}
    skipped = [v for v in variants if v.startswith("openvino-") and not has_openvino()]
    if skipped:
        out["skipped"] = {v: "openvino is not installed" for v in skipped}
    with tempfile.TemporaryDirectory() as tmp:
        files = export_variants(arch, Path(tmp))
        sessions = {name: make_session(name, arch, files, threads) for name in variants if name not in skipped}
        out["files_mb"] = {k: round(p.stat().st_size / 1e6, 1) for k, p in files.items()}
        for n in batches:
            times = Q.batch_ms(sessions, 240, batch=n, runs=runs, warmup=3)
            cost = {"fp32": forward_cost(model, n, 4), "int8-fc": forward_cost(model, n, 1), "bf16": forward_cost(model, n, 2, 2)}
            entry: dict[str, Any] = {"cost": cost, "variants": {}}
            for name, ms in times.items():
                entry["variants"][name] = {"median_ms": round(ms, 2), "speedup_vs_fp32": round(times["fp32"] / ms, 2)}
            out[f"batch{n}"] = entry
    return out


def add_roofline(net: dict[str, Any], bw_gbs: float, gflops: float, bf16_gflops: float) -> None:
    """Per variant: the roofline bound max(FLOPs / throughput, bytes / bandwidth) and the fraction of it reached."""
    for key, entry in net.items():
        if not key.startswith("batch"):
            continue
        for name, v in entry["variants"].items():
            c = entry["cost"][cost_key(name)]
            ceiling = bf16_gflops if name in BF16 else gflops
            bound_ms = 1000 * max(c["gflop"] / ceiling, c["bytes_mb"] / 1e3 / bw_gbs)
            v.update(roofline_bound_ms=round(bound_ms, 2), fraction_of_roofline=round(bound_ms / v["median_ms"], 3),
                     achieved_gflops=round(c["gflop"] / v["median_ms"] * 1e3, 1),
                     achieved_gbs=round(c["bytes_mb"] / v["median_ms"], 2))


def accuracy(arch: str, src: Path, subset: int, epochs: int) -> dict[str, Any]:
    """Train ``arch`` briefly in fp32 on a subset of ``src``, export it, return the card's variants."""
    from server.learn.config import TrainConfig
    from server.learn.model_export import export_run
    from server.synthetic.dataset import subset_dataset
    from server.learn.train import train

    with tempfile.TemporaryDirectory(prefix="bench-infer-acc-") as tmp:
        ds = subset_dataset(src, Path(tmp) / "ds", subset, max(1, subset // 4), max(1, subset // 2))
        cfg = TrainConfig(dataset=str(ds), model=arch, epochs=epochs, lr=1e-4, amp="off", device="cpu", log_every=1000)
        summary = train(cfg, Path(tmp) / "run", resume=False)
        card = export_run(Path(tmp) / "run", metrics={}, timing_runs=5)
    return {"train_frames": subset, "test_frames": max(1, subset // 2), "epochs": epochs,
            "best_val_loss": summary["best_val_loss"], "variants": card["variants"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nets", default="netconemb,netgated")
    ap.add_argument("--runs", type=int, default=20, help="timed runs per variant and batch size")
    ap.add_argument("--threads", type=int, default=2, help="ONNX Runtime intra-op threads (and torch's for the matmul probe)")
    ap.add_argument("--batches", default="1,5")
    ap.add_argument("--variants", default=",".join(ALL_VARIANTS), help="comma list (fp32 is always included)")
    ap.add_argument("--accuracy", type=Path, default=None, metavar="DATASET", help="train briefly, export, report the variants' MAE")
    ap.add_argument("--subset", type=int, default=300)
    ap.add_argument("--epochs", type=int, default=2)
    a = ap.parse_args()
    if a.accuracy:
        res = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "loadavg_before": os.getloadavg(), "dataset": str(a.accuracy),
               "nets": {arch: accuracy(arch, a.accuracy, a.subset, a.epochs) for arch in a.nets.split(",")}}
        res["loadavg_after"] = os.getloadavg()
        print(json.dumps(res, indent=2))
        return
    load_before = os.getloadavg()
    # The machine's limits are probed before each net and at the end, and the best probe counts:
    # on a shared machine one probe may land in a busy moment and understate the limit.
    variants = ["fp32"] + [v for v in a.variants.split(",") if v and v != "fp32"]
    unknown = sorted(set(variants) - set(ALL_VARIANTS))
    if unknown:
        ap.error(f"unknown variants {unknown}; known: {', '.join(ALL_VARIANTS)}")

    def probe() -> tuple[float, float, float]:
        return memory_bandwidth_gbs(), matmul_gflops(a.threads), matmul_gflops(a.threads, dtype=torch.bfloat16)

    probes = [probe()]
    result: dict[str, Any] = {"date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()), "loadavg_before": load_before,
                              "cpus": os.cpu_count(), "threads": a.threads,
                              "baseline": "fp32 model.onnx, sequential executor", "nets": {}}
    t0 = time.perf_counter()
    for arch in a.nets.split(","):
        result["nets"][arch] = bench_net(arch, a.runs, a.threads, [int(b) for b in a.batches.split(",")], variants)
        probes.append(probe())
    bw, gf, gf16 = (max(p[i] for p in probes) for i in range(3))
    result["machine"] = {"memory_bandwidth_gbs": round(bw, 1), "fp32_matmul_gflops": round(gf, 1), "bf16_matmul_gflops": round(gf16, 1),
                         "probes": [[round(x, 1) for x in p] for p in probes]}
    for net in result["nets"].values():
        add_roofline(net, bw, gf, gf16)
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    result["loadavg_after"] = os.getloadavg()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
