"""Synthetic framesets with realistic sizes, for the recorder's tests and benchmark.

A 240x240 scene of a floor, a wall and a few boxes, with sensor noise, encodes to a JPEG of
about 15-25 KB at quality 90 (like the sim's camera), and depth to a lossless 16-bit PNG.
Only numpy and the wire codecs are needed.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from robot_agent.codec import encode_color, encode_depth
from robot_agent.protocol import AppliedCommand, Frameset, Intrinsics, Mode
from robot_agent.safety import STEERING_LEVELS as LEVELS


def intrinsics(size: int = 240) -> Intrinsics:
    return Intrinsics(size, size, fx=0.8 * size, fy=0.8 * size, cx=size / 2, cy=size / 2)


def scene(rng: np.random.Generator, size: int = 240, noise: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """(RGB uint8, depth uint16 mm) of a random room corner with boxes."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    horizon = size * rng.uniform(0.35, 0.55)
    wall = np.array(rng.uniform(90, 220, 3), np.float32)
    floor = np.array(rng.uniform(40, 140, 3), np.float32)
    rgb = np.where((y < horizon)[..., None], wall * (0.8 + 0.2 * x[..., None] / size), floor * (0.6 + 0.4 * y[..., None] / size))
    depth = np.where(y < horizon, 4000.0 - 8 * x, 300.0 + 3500.0 * np.clip((size - y) / (size - horizon + 1), 0, 1))
    for _ in range(int(rng.integers(2, 5))):
        x0, y0 = rng.integers(0, size - 40, 2)
        w, h = rng.integers(20, 80, 2)
        rgb[y0 : y0 + h, x0 : x0 + w] = rng.uniform(0, 255, 3)
        depth[y0 : y0 + h, x0 : x0 + w] = rng.uniform(500, 3000)
    rgb = rgb + rng.normal(0, noise, rgb.shape)
    depth = depth + rng.normal(0, 3, depth.shape)
    depth[rng.random(depth.shape) < 0.01] = 0  # invalid pixels
    return np.clip(rgb, 0, 255).astype(np.uint8), np.clip(depth, 0, 65535).astype(np.uint16)


def framesets(n: int, *, seed: int = 0, t0_ns: int = 1_700_000_000_000_000_000, rate_hz: float = 30.0,
              size: int = 240, distinct: int | None = None) -> list[Frameset]:  # fmt: skip
    """``n`` framesets with seq 1..n at ``rate_hz``; labels cycle through the steering levels.

    ``distinct`` limits how many different images are encoded (the rest reuse them with new
    seq/time/label), which keeps long benchmark runs cheap to set up.
    """
    rng = np.random.default_rng(seed)
    k = intrinsics(size)
    images = [scene(rng, size) for _ in range(min(n, distinct or n))]
    encoded = [(encode_color(c), encode_depth(d)) for c, d in images]
    period = int(1e9 / rate_hz)
    out = []
    for i in range(n):
        jpeg, png = encoded[i % len(encoded)]
        applied = AppliedCommand(i + 1, 0.1, LEVELS[i % len(LEVELS)], Mode.TELEOP)
        out.append(Frameset(i + 1, t0_ns + i * period, k, applied, jpeg, png))
    return out


def renumber(fs: Frameset, seq: int, capture_ns: int) -> Frameset:
    """The same images under a new sequence number and capture time."""
    return replace(fs, seq=seq, capture_ns=capture_ns)
