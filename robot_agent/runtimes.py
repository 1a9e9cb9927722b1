"""The runtimes an exported ONNX model runs on, behind one session interface.

ONNX Runtime (the ``autopilot`` extra) runs every exported ONNX file. OpenVINO (the
``openvino`` extra) reads the same ``model.onnx`` and, asked for ``bf16``, runs its
convolutions and fully connected layers in bf16 (accumulating in fp32) on CPUs with AMX or
AVX-512 BF16: the ``openvino-bf16`` variant of ``server.learn.quantize``, about twice as
fast as ONNX Runtime fp32 at batch 5 on the CPU measured in docs/benchmarks.md. On a CPU
without bf16 support OpenVINO runs the model in fp32; :attr:`OpenVinoSession.precision`
says which it does.

A session's ``run(None, feeds)`` returns the graph's outputs in order, as ONNX Runtime's does.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from typing import Any

import numpy as np

ONNXRUNTIME = "onnxruntime"
OPENVINO = "openvino"


def has_openvino() -> bool:
    """Whether the OpenVINO runtime is installed (it is an optional extra)."""
    return importlib.util.find_spec("openvino") is not None


def ort_session(path: str | Path, threads: int | None = None, spin: bool = False) -> Any:
    """An ONNX Runtime CPU session on ``path``, all graph optimizations on, ``threads`` intra-op threads.

    Without ``spin`` the worker threads sleep between runs instead of busy-waiting: on a small
    robot CPU the spinning steals the cores the camera, the encoder and the loop need.
    """
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if not spin:
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if threads:
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


class OpenVinoSession:
    """An ONNX model compiled by OpenVINO's CPU plugin for latency, at ``precision`` (``bf16`` or ``f32``).

    ``precision`` is a hint: :attr:`precision` is what the compiled model actually runs at
    (``f32`` where the CPU has no bf16 arithmetic).
    """

    def __init__(self, path: str | Path, precision: str = "bf16", threads: int | None = None) -> None:
        # OpenVINO's conversion tools report usage over the network unless opted out; this path
        # only compiles an ONNX file, and the opt-out keeps any part of it from trying.
        os.environ.setdefault("OPENVINO_TELEMETRY_OPTOUT", "1")
        import openvino as ov

        if precision not in ("bf16", "f32"):
            raise ValueError(f"precision must be bf16 or f32, not {precision!r}")
        self.path = Path(path)
        config: dict[str, Any] = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": precision}
        if threads:
            config["INFERENCE_NUM_THREADS"] = int(threads)
        self.compiled = ov.Core().compile_model(str(self.path), "CPU", config)
        self.precision: str = self.compiled.get_property("INFERENCE_PRECISION_HINT").to_string()
        self._request = self.compiled.create_infer_request()
        self._outputs = list(self.compiled.outputs)

    def run(self, _names: Any, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        """The outputs (copies, in graph order) for ``feeds`` (input name -> array)."""
        result = self._request.infer(feeds)
        return [np.asarray(result[o]) for o in self._outputs]
