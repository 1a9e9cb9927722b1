"""Precision variants of an exported ONNX model: int8 FC weights, and bf16 on OpenVINO.

NetConEmb's first FC layer (28,800 x 2,880) is 332 MB of fp32 weights read on every forward,
so the net is memory-bound on a small CPU; NetGated's two 7,200 x 1,440 embeddings are 83 MB.
Storing those weights as int8 (per output channel, symmetric) reads 4x fewer bytes. The
activations are quantized per call (ONNX Runtime's dynamic ``MatMulInteger`` path, which has
VNNI kernels); the convolutions stay fp32, because ONNX Runtime's integer convolution is slower
than its fp32 one on this class of CPU (measured in ``bench/bench_infer.py``).

``torch.onnx.export`` writes ``nn.Linear`` as ``Gemm``, which the dynamic quantizer leaves
alone, so :func:`gemm_to_matmul` first rewrites every ``Gemm`` as ``MatMul`` + ``Add`` (exactly
the same arithmetic in fp32). The variant's accuracy is measured, never assumed: the export
step runs both files on the dataset's test split (:func:`onnx_predictions`) and records the
MAE delta in the model card; a variant whose MAE is more than 1 % worse is not deployable.

``openvino-bf16`` is no file of its own: the same ``model.onnx`` run by OpenVINO with its bf16
precision hint (convolutions and FC layers in bf16 on AMX / AVX-512 BF16, see
:mod:`robot_agent.runtimes`). It is the fastest variant at batch 5 on this class of CPU; the
export measures its MAE like the others', so its card entry says whether it may drive.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from dataclasses import dataclass

import numpy as np

from robot_agent.runtimes import ONNXRUNTIME, OPENVINO, OpenVinoSession, has_openvino, ort_session


@dataclass(frozen=True)
class Variant:
    """One way to run an export: its file in ``export/``, the runtime, and what the card says about its arithmetic."""

    file: str
    runtime: str  # robot_agent.runtimes.ONNXRUNTIME or OPENVINO
    precision: str
    precision_hint: str | None = None  # OpenVINO's INFERENCE_PRECISION_HINT


VARIANTS: dict[str, Variant] = {
    "fp32": Variant("model.onnx", ONNXRUNTIME, "fp32 everywhere"),
    "int8-fc": Variant("model_int8fc.onnx", ONNXRUNTIME, (
        "fully connected weights int8 (per output channel, symmetric), activations quantized per call to uint8; "
        "convolutions, pooling and normalization fp32")),
    "openvino-bf16": Variant("model.onnx", OPENVINO, (
        "model.onnx on OpenVINO's CPU plugin with its bf16 hint: convolutions and fully connected layers in bf16 "
        "(weights and activations; AMX / AVX-512 BF16, fp32 accumulation), normalization and output fp32"), "bf16"),
}
MAX_MAE_DELTA_PCT = 1.0  # a variant may be at most this much worse (relative test MAE) to be deployable


def gemm_to_matmul(model: Any) -> Any:
    """Rewrite each ``Gemm(A, B, C)`` (alpha = beta = 1, no transA) as ``MatMul(A, B') + C``, in place.

    ``B'`` is the weight initializer in (in, out) layout (transposed once here if ``transB``).
    Returns the same ``onnx.ModelProto``.
    """
    from onnx import helper, numpy_helper

    graph = model.graph
    inits = {i.name: i for i in graph.initializer}
    nodes = []
    for node in graph.node:
        if node.op_type != "Gemm":
            nodes.append(node)
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        if attrs.get("alpha", 1.0) != 1.0 or attrs.get("beta", 1.0) != 1.0 or attrs.get("transA", 0):
            raise ValueError(f"Gemm {node.name} has alpha/beta/transA the rewrite does not handle")
        if node.input[1] not in inits:
            raise ValueError(f"Gemm {node.name} has a weight that is not a constant")
        w = numpy_helper.to_array(inits[node.input[1]])
        if attrs.get("transB", 0):
            w = w.T
        w_name = f"{node.input[1]}_in_out"
        graph.initializer.remove(inits[node.input[1]])
        graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(w), w_name))
        product = f"{node.output[0]}_matmul"
        nodes.append(helper.make_node("MatMul", [node.input[0], w_name], [product], name=f"{node.name}_matmul"))
        if len(node.input) > 2 and node.input[2]:
            nodes.append(helper.make_node("Add", [product, node.input[2]], [node.output[0]], name=f"{node.name}_bias"))
        else:
            nodes.append(helper.make_node("Identity", [product], [node.output[0]], name=f"{node.name}_out"))
    del graph.node[:]
    graph.node.extend(nodes)
    return model


def quantize_fc(src: str | Path, dst: str | Path) -> None:
    """Write ``dst``: ``src`` with every fully connected layer's weights in int8 (see the module doc)."""
    import logging

    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    with tempfile.TemporaryDirectory() as tmp:
        matmul = Path(tmp) / "matmul.onnx"
        onnx.save(gemm_to_matmul(onnx.load(str(src))), str(matmul))
        # the quantizer logs a pre-processing hint on every call; it does not apply to MatMul-only
        level = logging.getLogger().level
        logging.getLogger().setLevel(logging.ERROR)
        try:
            quantize_dynamic(str(matmul), str(dst), op_types_to_quantize=["MatMul"], weight_type=QuantType.QInt8,
                             per_channel=True)
        finally:
            logging.getLogger().setLevel(level)


def session(path: str | Path, threads: int | None = None) -> Any:
    """An ONNX Runtime CPU session on ``path`` with all graph optimizations and ``threads`` intra-op threads.

    Its threads spin between runs (ONNX Runtime's default), the fastest setting for back-to-back runs.
    """
    return ort_session(path, threads, spin=True)


def variant_session(name: str, export_dir: Path, threads: int | None = None) -> Any:
    """A session running variant ``name`` of the export in ``export_dir`` (``run(None, feeds)``)."""
    v = VARIANTS[name]
    path = export_dir / v.file
    if v.runtime == OPENVINO:
        return OpenVinoSession(path, v.precision_hint or "f32", threads)
    return session(path, threads)


def onnx_predictions(sess: Any, color: np.ndarray, depth: np.ndarray, idx: np.ndarray, batch: int = 5) -> np.ndarray:
    """omega (float64) for raw frames ``color[idx]`` (uint8 NHWC) and ``depth[idx]`` (uint16 mm), in batches."""
    out = []
    for start in range(0, len(idx), batch):
        b = idx[start:start + batch]
        feed = {"rgb": np.ascontiguousarray(color[b]), "depth": np.asarray(depth[b], dtype=np.float32)}
        out.append(sess.run(None, feed)[0])
    return np.concatenate(out).astype(np.float64) if out else np.zeros(0)


def batch_ms(sessions: dict[str, Any], size: int, batch: int = 5, runs: int = 10, warmup: int = 3) -> dict[str, float]:
    """Median wall time (ms) of one run on a batch of random raw frames, per session.

    The sessions take turns (A, B, A, B, ...), so other load on the machine hits them alike.
    """
    g = np.random.default_rng(0)
    feed = {"rgb": g.integers(0, 256, (batch, size, size, 3), dtype=np.uint8),
            "depth": g.integers(0, 6000, (batch, size, size)).astype(np.float32)}
    times: dict[str, list[float]] = {k: [] for k in sessions}
    for i in range(warmup + runs):
        for name, sess in sessions.items():
            t0 = time.perf_counter()
            sess.run(None, feed)
            if i >= warmup:
                times[name].append(1000 * (time.perf_counter() - t0))
    return {k: statistics.median(v) for k, v in times.items()}


def measure_variants(export_dir: Path, ds: Any | None, size: int, timing_runs: int = 10) -> dict[str, Any]:
    """Per variant: file, runtime, precision, size, batch-5 time and test MAE; the delta vs fp32 and deployability.

    ``ds`` is the run's :class:`~server.learn.data.DatasetFiles` (None when it is gone: then the
    MAE cannot be measured and only fp32 is deployable). An OpenVINO variant where OpenVINO is
    not installed is listed as not deployable, with the reason.
    """
    threads = min(2, os.cpu_count() or 1)
    present = {name: v for name, v in VARIANTS.items() if (export_dir / v.file).exists()}
    runnable = {name: v for name, v in present.items() if v.runtime != OPENVINO or has_openvino()}
    sessions = {name: variant_session(name, export_dir, threads) for name in runnable}
    times = batch_ms(sessions, size, runs=timing_runs)
    out: dict[str, Any] = {}
    for name, v in present.items():
        path = export_dir / v.file
        entry: dict[str, Any] = {"file": v.file, "runtime": v.runtime, "precision": v.precision, "bytes": path.stat().st_size,
                                 "threads": threads}
        if v.precision_hint:
            entry["precision_hint"] = v.precision_hint
        if name not in sessions:
            entry.update(batch5_ms=None, mae_delta_pct=None, deployable=False,
                         not_deployable_because=f"{v.runtime} is not installed where the model was exported")
            out[name] = entry
            continue
        sess = sessions[name]
        entry["batch5_ms"] = round(times[name], 2)
        if isinstance(sess, OpenVinoSession):
            entry["inference_precision"] = sess.precision  # what this CPU ran: f32 where it has no bf16
        if ds is not None and len(ds.splits["test"]):
            idx = ds.splits["test"]
            pred = onnx_predictions(sess, ds.color, ds.depth, idx)
            entry["test_mae"] = float(np.mean(np.abs(pred - np.asarray(ds.labels[idx], dtype=np.float64))))
            entry["test_n"] = len(idx)
        out[name] = entry
    base = out.get("fp32", {}).get("test_mae")
    for name, entry in out.items():
        if name == "fp32":
            entry["mae_delta_pct"], entry["deployable"] = 0.0, True
        elif "not_deployable_because" in entry:
            continue
        elif base is None or "test_mae" not in entry:
            entry["mae_delta_pct"], entry["deployable"] = None, False
            entry["not_deployable_because"] = "test MAE not measured (dataset unavailable)"
        else:
            delta = 100.0 * (entry["test_mae"] - base) / max(base, 1e-12)
            entry["mae_delta_pct"] = round(delta, 4)
            entry["deployable"] = delta <= MAX_MAE_DELTA_PCT
            if not entry["deployable"]:
                entry["not_deployable_because"] = f"test MAE {delta:+.2f} % vs fp32 (limit +{MAX_MAE_DELTA_PCT:g} %)"
    return out
