"""Choosing where and how to compute: CUDA if present, else CPU with bf16 autocast where it pays.

On CPU, bf16 autocast only helps where the hardware has native bf16 dot products (AVX-512 BF16
or AMX); elsewhere oneDNN emulates it and it is slower than fp32. We read the CPU flags from
``/proc/cpuinfo`` (Linux) because torch reports only the vector ISA ("AVX512"), not BF16.
"""

from __future__ import annotations

import logging
import platform
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import torch

log = logging.getLogger("steerlab.learn.device")


@dataclass
class DeviceChoice:
    """The device, the autocast dtype (None = fp32) and the memory format to train/infer with."""

    device: torch.device
    amp_dtype: torch.dtype | None
    channels_last: bool
    name: str

    def autocast(self) -> torch.autocast:
        """An autocast context (disabled when amp_dtype is None)."""
        return torch.autocast(self.device.type, dtype=self.amp_dtype or torch.float32, enabled=self.amp_dtype is not None)

    @property
    def precision(self) -> str:
        """What the numbers are computed in: "fp32", "bf16" or "fp16"."""
        return {None: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}[self.amp_dtype]

    def describe(self) -> dict[str, object]:
        return {"device": str(self.device), "amp": str(self.amp_dtype).replace("torch.", "") if self.amp_dtype else "fp32",
                "channels_last": self.channels_last, "name": self.name}


def cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def cpu_has_native_bf16() -> bool:
    flags = cpu_flags()
    return bool(torch.backends.mkldnn.is_available() and ({"avx512_bf16", "amx_bf16"} & flags))  # type: ignore[no-untyped-call]  # unannotated in torch


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "cpu"


def choose_device(requested: str = "auto", amp: str = "auto") -> DeviceChoice:
    """requested: "auto" | "cpu" | "cuda" | "cuda:N"; amp: "auto" | "bf16" | "fp16" | "off"."""
    if requested == "auto":
        requested = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(requested)
    if device.type == "cuda":
        name = torch.cuda.get_device_name(device)
        auto_dtype: torch.dtype | None = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    else:
        name = cpu_name()
        auto_dtype = torch.bfloat16 if cpu_has_native_bf16() else None
    dtype = {"auto": auto_dtype, "bf16": torch.bfloat16, "fp16": torch.float16, "off": None}[amp]
    if device.type == "cpu" and amp == "bf16" and auto_dtype is None:
        log.warning("bf16 asked for on a CPU without bf16 arithmetic (%s: no AVX-512 BF16 or AMX): oneDNN emulates it, "
                    "6 to 9x slower than fp32 on an AVX2 CPU (docs/benchmarks.md); --amp auto picks fp32 here", name)
    return DeviceChoice(device=device, amp_dtype=dtype, channels_last=True, name=name)


@contextmanager
def strict_fp32() -> Iterator[None]:
    """Inside, fp32 convolutions and matmuls on CUDA run in IEEE fp32, not TF32 (restored after).

    PyTorch lets cuDNN convolutions use TF32 by default, whose 10-bit mantissa is far coarser
    than the errors Tables 2 and 3 resolve. No effect on CPU.
    """
    cudnn_conv = getattr(torch.backends.cudnn, "conv", None)
    cuda_matmul = torch.backends.cuda.matmul
    if cudnn_conv is not None and hasattr(cudnn_conv, "fp32_precision"):  # torch >= 2.9: the per-backend API
        saved = (cudnn_conv.fp32_precision, cuda_matmul.fp32_precision)
        cudnn_conv.fp32_precision, cuda_matmul.fp32_precision = "ieee", "ieee"
        try:
            yield
        finally:
            cudnn_conv.fp32_precision, cuda_matmul.fp32_precision = saved
        return
    legacy = (torch.backends.cudnn.allow_tf32, cuda_matmul.allow_tf32)
    torch.backends.cudnn.allow_tf32, cuda_matmul.allow_tf32 = False, False
    try:
        yield
    finally:
        torch.backends.cudnn.allow_tf32, cuda_matmul.allow_tf32 = legacy
