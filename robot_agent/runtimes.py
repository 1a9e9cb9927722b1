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
from dataclasses import dataclass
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

    The exported graphs have a dynamic batch dimension. Compiled with it left dynamic, OpenVINO's
    CPU plugin ran NetGated at batch 5 in 13.7 ms; compiled for the batch size it is given, in
    10.9 ms (NetConEmb 19.8 -> 17.2 ms; docs/benchmarks.md). So the session compiles one static
    copy per batch size it meets (``batch`` at once: 1, the agent's), up to
    :data:`STATIC_BATCHES` sizes; any further size runs on the dynamic compile. ``static=False``
    keeps to the dynamic compile (the benchmark's baseline).
    """

    STATIC_BATCHES = 4

    def __init__(self, path: str | Path, precision: str = "bf16", threads: int | None = None, batch: int | None = 1,
                 static: bool = True) -> None:
        # OpenVINO's conversion tools report usage over the network unless opted out; this path
        # only compiles an ONNX file, and the opt-out keeps any part of it from trying.
        os.environ.setdefault("OPENVINO_TELEMETRY_OPTOUT", "1")
        import openvino as ov

        if precision not in ("bf16", "f32"):
            raise ValueError(f"precision must be bf16 or f32, not {precision!r}")
        self.path = Path(path)
        self._core = ov.Core()
        self._config: dict[str, Any] = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": precision}
        if threads:
            self._config["INFERENCE_NUM_THREADS"] = int(threads)
        self._static: dict[int, _Compiled] = {}
        self._dynamic: _Compiled | None = None
        self._max_static = self.STATIC_BATCHES if static else 0
        first = self._for_batch(batch) if batch else self._dynamic_compile()
        self.precision: str = first.model.get_property("INFERENCE_PRECISION_HINT").to_string()

    def _compile(self, model: Any) -> _Compiled:
        compiled = self._core.compile_model(model, "CPU", self._config)
        return _Compiled(compiled, compiled.create_infer_request(), list(compiled.outputs))

    def _dynamic_compile(self) -> _Compiled:
        if self._dynamic is None:
            self._dynamic = self._compile(str(self.path))
        return self._dynamic

    def _for_batch(self, batch: int) -> _Compiled:
        """The compile for inputs of ``batch`` rows: a static one while there is room, else the dynamic one."""
        if batch in self._static:
            return self._static[batch]
        if len(self._static) >= self._max_static:
            return self._dynamic_compile()
        model = self._core.read_model(str(self.path))
        shapes = {}
        for inp in model.inputs:
            shape = inp.get_partial_shape()
            if shape.rank.is_dynamic or not all(d.is_static for d in list(shape)[1:]):
                return self._dynamic_compile()  # a static copy may only fix the batch
            shape[0] = batch
            shapes[inp.get_any_name()] = shape
        model.reshape(shapes)
        self._static[batch] = self._compile(model)
        return self._static[batch]

    @property
    def static_batches(self) -> list[int]:
        """The batch sizes compiled statically so far."""
        return sorted(self._static)

    def run(self, _names: Any, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        """The outputs (copies, in graph order) for ``feeds`` (input name -> array)."""
        c = self._for_batch(len(next(iter(feeds.values()))))
        result = c.request.infer(feeds)
        return [np.asarray(result[o]) for o in c.outputs]


@dataclass
class _Compiled:
    """One OpenVINO compile of the model with its infer request and outputs."""

    model: Any
    request: Any
    outputs: list[Any]
