"""Image codecs of the wire format: JPEG color, lossless 16-bit PNG depth.

Kept apart from :mod:`robot_agent.protocol` so that the protocol itself needs only the
standard library; this module needs OpenCV and NumPy.
"""

from __future__ import annotations

import cv2
import numpy as np

from robot_agent.protocol import MalformedField

DEFAULT_JPEG_QUALITY = 90
_PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1]


def encode_color(rgb: np.ndarray, quality: int = DEFAULT_JPEG_QUALITY) -> bytes:
    """Encode an HxWx3 uint8 RGB image as JPEG."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"color must be HxWx3 uint8, got {rgb.dtype} {rgb.shape}")
    if not 1 <= quality <= 100:
        raise ValueError(f"JPEG quality {quality} outside 1..100")
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def decode_color(jpeg: bytes) -> np.ndarray:
    """Decode JPEG bytes to HxWx3 uint8 RGB, or raise MalformedField."""
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR) if jpeg else None
    if img is None:
        raise MalformedField("color is not a decodable JPEG")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def encode_depth(depth_mm: np.ndarray) -> bytes:
    """Encode an HxW uint16 depth image (mm) as lossless 16-bit PNG."""
    if depth_mm.dtype != np.uint16 or depth_mm.ndim != 2:
        raise ValueError(f"depth must be HxW uint16, got {depth_mm.dtype} {depth_mm.shape}")
    ok, buf = cv2.imencode(".png", depth_mm, _PNG_FAST)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def decode_depth(png: bytes) -> np.ndarray:
    """Decode 16-bit PNG bytes to HxW uint16 millimetres, or raise MalformedField."""
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED) if png else None
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise MalformedField("depth is not a 16-bit single-channel PNG")
    return img


def colorize_depth(depth_mm: np.ndarray, max_mm: int = 5000) -> np.ndarray:
    """Map depth to an RGB false-color image for display; invalid pixels are black."""
    d = np.clip(depth_mm.astype(np.float32) * (255.0 / max_mm), 0, 255).astype(np.uint8)
    color = cv2.applyColorMap(255 - d, cv2.COLORMAP_TURBO)
    color[depth_mm == 0] = 0
    rgb: np.ndarray = cv2.cvtColor(color, cv2.COLOR_BGR2RGB)
    return rgb
