"""The autopilot: an exported steering model that drives the agent in autopilot mode.

:func:`load_model` opens an export of ``server/learn/model_export.py`` (``model.onnx`` with ONNX
Runtime, the optional extra ``autopilot``; ``model.onnx`` in bf16 with OpenVINO, the optional
extra ``openvino``, when the pushed card asks for the ``openvino-bf16`` variant; or ``model.ts``
with TorchScript, which needs torch) as a :class:`Predictor`: raw camera arrays in (RGB uint8, depth in millimetres), angular
velocity (and NetGated's two gates) out; the normalization is inside the model.

:class:`AutopilotSource` is the agent's CommandSource for autopilot mode. Inference never
runs in the agent's loop: ``propose`` drops the newest frame into a one-slot mailbox and
returns the newest finished prediction, while a thread of its own runs the model on the
latest frame. A slow model therefore lowers the autopilot rate (``status()["hz"]``), never
the frame rate, and frames that arrive while the model is busy are skipped, not queued.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from robot_agent.hardware.base import CameraFrame
from robot_agent.protocol import Mode
from robot_agent.safety import LINEAR_SPEED

log = logging.getLogger("steerlab.autopilot")

BACKENDS = ("auto", "onnx", "openvino", "torchscript")
ONNX_FILE = "model.onnx"
TS_FILE = "model.ts"


class Predictor(Protocol):
    """One loaded model. ``predict`` takes one frame and is called from one thread at a time."""

    backend: str
    path: Path

    def predict(self, rgb: np.ndarray, depth_mm: np.ndarray) -> tuple[float, tuple[float, float] | None]:
        """(omega rad/s, (w_rgb, w_depth) or None) for rgb (H,W,3) uint8 and depth (H,W) mm."""


class _SessionPredictor:
    """One frame through an ONNX session (:mod:`robot_agent.runtimes`): omega and, for NetGated, the gates."""

    backend = "onnx"
    session: Any
    path: Path

    def predict(self, rgb: np.ndarray, depth_mm: np.ndarray) -> tuple[float, tuple[float, float] | None]:
        feeds = {"rgb": np.ascontiguousarray(rgb, np.uint8)[None], "depth": np.asarray(depth_mm, np.float32)[None]}
        out = self.session.run(None, feeds)
        gates = None
        if len(out) > 1:
            gates = (float(out[1][0, 0]), float(out[1][0, 1]))
        return float(out[0][0]), gates


class OnnxPredictor(_SessionPredictor):
    """An ONNX model on ONNX Runtime's CPU provider, all graph optimizations on."""

    backend = "onnx"

    def __init__(self, path: str | Path, threads: int | None = None, spin: bool = False) -> None:
        from robot_agent.runtimes import ort_session

        self.path = Path(path)
        self.threads = threads
        self.precision = "fp32"
        self.session = ort_session(self.path, threads, spin)
        self.outputs = [o.name for o in self.session.get_outputs()]


class OpenVinoPredictor(_SessionPredictor):
    """An ONNX model on OpenVINO's CPU plugin at ``precision`` (bf16 where the CPU has it, see :mod:`robot_agent.runtimes`)."""

    backend = "openvino"

    def __init__(self, path: str | Path, threads: int | None = None, precision: str = "bf16") -> None:
        from robot_agent.runtimes import OpenVinoSession

        self.path = Path(path)
        self.threads = threads
        self.session = OpenVinoSession(self.path, precision, threads)
        self.precision = self.session.precision


class TorchScriptPredictor:
    """A TorchScript model on the CPU, in inference mode."""

    backend = "torchscript"

    def __init__(self, path: str | Path, threads: int | None = None) -> None:
        import torch

        self.path = Path(path)
        self.threads = threads
        if threads:
            torch.set_num_threads(int(threads))
        self._torch = torch
        self.module = torch.jit.load(str(self.path), map_location="cpu").eval()  # type: ignore[no-untyped-call]

    def predict(self, rgb: np.ndarray, depth_mm: np.ndarray) -> tuple[float, tuple[float, float] | None]:
        torch = self._torch
        with torch.inference_mode():
            out = self.module(torch.from_numpy(np.ascontiguousarray(rgb, np.uint8)[None]),
                              torch.from_numpy(np.asarray(depth_mm, np.float32)[None]))
        if isinstance(out, (tuple, list)):
            g = out[1][0]
            return float(out[0][0]), (float(g[0]), float(g[1]))
        return float(out[0]), None


def resolve_model_file(path: str | Path, backend: str = "auto") -> tuple[Path, str]:
    """The model file and backend for ``path``: a ``.onnx``/``.ts`` file, or a folder holding them.

    With ``auto`` a folder resolves to ONNX when onnxruntime is installed (it is the faster of
    the two on the CPUs measured, see docs/deploy.md), else to TorchScript. ``openvino`` runs
    the folder's ``model.onnx`` on OpenVINO.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, not {backend!r}")
    p = Path(path)
    if p.is_dir():
        onnx_file, ts_file = p / ONNX_FILE, p / TS_FILE
        if backend in ("onnx", "openvino") or (backend == "auto" and onnx_file.exists() and _has_onnxruntime()):
            p = onnx_file
        elif ts_file.exists() or backend == "torchscript":
            p = ts_file
        else:
            p = onnx_file
    if not p.exists():
        raise FileNotFoundError(f"no model at {p}")
    if backend == "auto":
        backend = "onnx" if p.suffix == ".onnx" else "torchscript"
    return p, backend


def _has_onnxruntime() -> bool:
    import importlib.util

    return importlib.util.find_spec("onnxruntime") is not None


def card_runtime(card: dict[str, Any] | None) -> tuple[str, str] | None:
    """(runtime, precision) a model's card asks for (a pushed variant's ``variant`` block), or None.

    The Deploy page pushes ``openvino-bf16`` as the same ``model.onnx`` as fp32 with a card
    whose ``variant`` says ``runtime: openvino``; every other card leaves the choice to the backend.
    """
    variant = (card or {}).get("variant") or {}
    if variant.get("runtime") == "openvino":
        return "openvino", str(variant.get("precision_hint") or "bf16")
    return None


def load_model(path: str | Path, backend: str = "auto", threads: int | None = None,
               card: dict[str, Any] | None = None) -> Predictor:
    """Open an exported model (file or export folder) with ONNX Runtime, OpenVINO or TorchScript.

    With ``auto``, a ``card`` that names OpenVINO (see :func:`card_runtime`) picks OpenVINO at the
    card's precision. Where OpenVINO is not installed, the ONNX file runs on ONNX Runtime in fp32
    instead, and a warning says so.
    """
    precision = "bf16"
    wanted = card_runtime(card) if backend == "auto" else None
    if wanted is not None:
        backend, precision = wanted
    file, backend = resolve_model_file(path, backend)
    if backend == "openvino":
        from robot_agent.runtimes import has_openvino

        if has_openvino():
            return OpenVinoPredictor(file, threads, precision)
        log.warning("OpenVINO is not installed (pip install 'steerlab[openvino]'): running %s on ONNX Runtime in fp32 "
                    "instead of OpenVINO %s", file, precision)
        backend = "onnx"
    if backend == "onnx":
        return OnnxPredictor(file, threads)
    return TorchScriptPredictor(file, threads)


def file_sha256(path: str | Path, block: int = 1 << 20) -> str:
    """Hex SHA-256 of a file, read in blocks (models can be hundreds of MB)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


@dataclass
class ModelInfo:
    """What the agent reports about the model that drives: shown on the Drive page."""

    name: str
    sha256: str
    backend: str
    path: str
    card: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        return {"model": self.name, "sha256": self.sha256, "backend": self.backend,
                "arch": self.card.get("arch"), "run": self.card.get("run")}


def describe(predictor: Predictor, name: str | None = None, card: dict[str, Any] | None = None) -> ModelInfo:
    """A :class:`ModelInfo` for a loaded predictor, reading ``model_card.json`` next to it if any."""
    if card is None:
        card_file = predictor.path.parent / "model_card.json"
        if card_file.exists():
            import json

            try:
                card = json.loads(card_file.read_text())
            except (OSError, ValueError):
                card = None
    card = card or {}
    label = name or (f"{card.get('arch')}:{card.get('run')}" if card.get("run") else predictor.path.parent.name)
    return ModelInfo(label, file_sha256(predictor.path), predictor.backend, str(predictor.path), card)


@dataclass
class _Prediction:
    omega: float
    gates: tuple[float, float] | None
    frame_handoff_ns: int  # perf counter when the frame was handed over
    pre_ms: float | None  # capture -> handoff by the frame's clock; None if that clock is not the wall clock
    inference_ms: float
    served: bool = False


class AutopilotSource:
    """Drives from a :class:`Predictor` on a thread of its own (see the module docstring).

    ``propose`` returns ``(0.1, omega, Mode.AUTOPILOT)`` for the newest prediction, or None
    before the first one and whenever the newest is older than ``max_age_s`` (a stuck model).
    The agent quantizes (or clamps) omega itself.
    """

    name = "autopilot"

    def __init__(self, predictor: Predictor, info: ModelInfo | None = None, *, warmup: bool = True,
                 max_age_s: float = 0.5) -> None:
        self.predictor = predictor
        self.info = info or describe(predictor)
        self._cv = threading.Condition()
        self._frame: CameraFrame | None = None
        self._frame_t: tuple[int, float | None] = (0, 0.0)
        self._latest: _Prediction | None = None
        self._closed = False
        self.predictions = 0
        self.skipped = 0
        self.errors = 0
        self._hz = 0.0
        self._hz_t0, self._hz_n = time.perf_counter(), 0
        self._latency_ms: float | None = None
        self._handoff_ms: float | None = None
        self._warmup = warmup
        self.max_age_ns = int(max_age_s * 1e9)
        self.stale = 0
        self.ready = threading.Event()
        self._thread = threading.Thread(target=self._work, name="autopilot", daemon=True)
        self._thread.start()

    # -- agent loop side (must never block on the model) ------------------------------------

    def propose(self, frame: CameraFrame, now_ns: int) -> tuple[float, float, Mode] | None:
        handoff = time.perf_counter_ns()
        pre = (time.time_ns() - frame.capture_ns) / 1e6
        # A camera on the wall clock gives a small positive figure; the sim's clock (sim time
        # mapped to wall time) drifts, so then only handoff -> applied is measured.
        with self._cv:
            if self._frame is not None:
                self.skipped += 1
            self._frame, self._frame_t = frame, (handoff, pre if 0 <= pre < 250 else None)
            self._cv.notify()
            p = self._latest
            if p is None:
                return None
            if handoff - p.frame_handoff_ns > self.max_age_ns:
                # The model thread is stuck (or far too slow): offer nothing rather than an old
                # steering angle. (The agent then stops in autopilot mode where it supports that.)
                self.stale += 1
                return None
            if not p.served:
                p.served = True
                # Served now: the agent applies it right after this call returns.
                self._handoff_ms = (time.perf_counter_ns() - p.frame_handoff_ns) / 1e6
                self._latency_ms = None if p.pre_ms is None else p.pre_ms + self._handoff_ms
        return LINEAR_SPEED, p.omega, Mode.AUTOPILOT

    def status(self) -> dict[str, Any]:
        """Published by the agent in ``State.extra["autopilot"]`` (and so recorded)."""
        p = self._latest
        return {
            **self.info.summary(),
            "raw": None if p is None else round(p.omega, 5),
            "gates": None if p is None or p.gates is None else [round(g, 4) for g in p.gates],
            "inference_ms": None if p is None else round(p.inference_ms, 2),
            "latency_ms": None if self._latency_ms is None else round(self._latency_ms, 2),  # capture -> applied
            "handoff_ms": None if self._handoff_ms is None else round(self._handoff_ms, 2),  # frame given -> applied
            "hz": round(self._hz, 2),
            "predictions": self.predictions,
            "skipped_frames": self.skipped,
            "errors": self.errors,
            "stale": self.stale,
            "threads": getattr(self.predictor, "threads", None),
        }

    def close(self) -> None:
        """Stop the inference thread (the agent calls this when the model is replaced)."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=10)

    # -- inference thread --------------------------------------------------------------------

    def _work(self) -> None:
        if self._warmup:
            try:
                self.predictor.predict(np.zeros((240, 240, 3), np.uint8), np.zeros((240, 240), np.float32))
            except Exception:  # noqa: BLE001 - a model that fails here fails below too, counted
                log.exception("autopilot warm-up failed")
        self.ready.set()
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._frame is not None or self._closed)
                if self._closed:
                    return
                frame, (handoff, pre) = self._frame, self._frame_t
                self._frame = None
            assert frame is not None
            t0 = time.perf_counter()
            try:
                omega, gates = self.predictor.predict(frame.color, frame.depth_mm)
            except Exception:  # noqa: BLE001 - keep driving on the last good output, count it
                self.errors += 1
                if self.errors <= 10 or self.errors % 1000 == 0:
                    log.exception("autopilot inference failed (%d so far)", self.errors)
                continue
            if not np.isfinite(omega):
                self.errors += 1
                continue
            pred = _Prediction(omega, gates, handoff, pre, (time.perf_counter() - t0) * 1e3)
            with self._cv:
                self._latest = pred
                self.predictions += 1
            self._hz_n += 1
            elapsed = time.perf_counter() - self._hz_t0
            if elapsed >= 1.0:
                self._hz, self._hz_t0, self._hz_n = self._hz_n / elapsed, time.perf_counter(), 0


def autopilot_from_path(path: str | Path, backend: str = "auto", threads: int | None = None,
                        name: str | None = None) -> AutopilotSource:
    """Load a model file or export folder and wrap it as the agent's autopilot."""
    predictor = load_model(path, backend, threads)
    return AutopilotSource(predictor, describe(predictor, name))


def activator(agent: Any, backend: str = "auto", threads: int | None = None) -> Any:
    """The deploy service's ``activate`` callback: load an installed model and make it drive.

    The model is loaded (and warmed up) before it replaces the old one, so a model that fails
    to load raises here and the old autopilot keeps driving.
    """

    def activate(model: Any) -> None:
        predictor = load_model(model.path, backend, threads, card=model.card)
        source = AutopilotSource(predictor, ModelInfo(model.name, model.sha256, predictor.backend, model.path, model.card))
        source.ready.wait(30)
        agent.set_autopilot(source)

    return activate
