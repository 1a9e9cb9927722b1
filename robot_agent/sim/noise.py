"""A RealSense D415-like sensor model applied to the ideal rendered RGB-D images.

Depth, per pixel, in this order:

1. Stereo occlusion: points the second imager (baseline 55 mm to the right) cannot see
   read 0. That is the band of invalid pixels a real D415 shows left of near objects.
2. Range noise with the standard deviation of Intel's stereo formula,
   ``sigma_z = z**2 * subpixel / (focal_px * baseline)``: it grows with the square of the
   distance (about 1.5 mm at 1 m, 6 mm at 2 m, 36 mm at 5 m with subpixel 0.08 and the
   native 1280-px focal length).
3. Random dropouts, more often far away (weak texture, low signal).
4. Anything outside 0.16 .. 10 m reads 0, as does anything the renderer saw as "nothing".

Color gets a little Gaussian sensor noise. All randomness is drawn from banks made once
from the seed and sampled at a random offset each frame: seeded, reproducible, and about
ten times cheaper than drawing fresh normals per pixel.

A frame's randomness is only those offsets: :meth:`SensorNoise.draw` takes them from the seeded
stream (on the capturing thread, in capture order), and :meth:`SensorNoise.apply_color` and
:meth:`SensorNoise.apply_depth` are pure functions of the images and the draw, so they may run
on any thread, in any order, and still give the same frame for the same seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_DEPTH_M = 0.16
MAX_DEPTH_M = 10.0


Offset = tuple[int, int]


@dataclass(frozen=True)
class NoiseDraw:
    """One frame's random offsets into the banks: color, depth range noise, depth dropouts
    (None where that part of the model is off)."""

    color: Offset | None
    normal: Offset | None
    uniform: Offset | None


@dataclass(frozen=True)
class NoiseParams:
    """Knobs of the D415 model. ``enabled=False`` gives ideal images (ranges still apply)."""

    enabled: bool = True
    baseline_m: float = 0.055
    native_focal_px: float = 1005.0  # 1280 px across 65 deg
    subpixel: float = 0.08
    dropout: float = 0.003
    far_dropout: float = 0.03  # extra dropout probability at 10 m, growing with z^2
    occlusion: bool = True
    color_sigma: float = 2.0


class SensorNoise:
    """Turns ideal z-depth (m, float32) and RGB into D415-like uint16 mm and uint8 RGB."""

    def __init__(self, width: int, height: int, focal_px: float, params: NoiseParams, seed: int) -> None:
        self.params = params
        self.w, self.h = width, height
        # Disparity in output pixels per 1/m: the occlusion test runs at output resolution.
        self._fb_px = focal_px * params.baseline_m
        self._k = params.subpixel / (params.native_focal_px * params.baseline_m)
        self.rng = np.random.default_rng([seed, 0xD415])
        if params.enabled:
            self._normal = self.rng.standard_normal((2 * height, 2 * width), dtype=np.float32)
            self._uniform = self.rng.random((2 * height, 2 * width), dtype=np.float32)
            self._color = np.round(self.rng.standard_normal((2 * height, 2 * width, 3)) * params.color_sigma
                                   ).astype(np.int16)
        self._cols = np.arange(width, dtype=np.float32)[None, :]

    def _offset(self) -> Offset:
        return int(self.rng.integers(0, self.h)), int(self.rng.integers(0, self.w))

    def _window(self, bank: np.ndarray, at: Offset) -> np.ndarray:
        oy, ox = at
        return bank[oy:oy + self.h, ox:ox + self.w]

    @property
    def _color_on(self) -> bool:
        return self.params.enabled and self.params.color_sigma > 0

    def draw(self) -> NoiseDraw:
        """The next frame's offsets, in the stream's fixed order: color, then depth's two."""
        color = self._offset() if self._color_on else None
        if not self.params.enabled:
            return NoiseDraw(color, None, None)
        normal = self._offset()
        return NoiseDraw(color, normal, self._offset())

    def depth_mm(self, z: np.ndarray) -> np.ndarray:
        """uint16 millimetres from ideal z-depth in metres (beyond 10 m = no return); draws now."""
        if not self.params.enabled:
            return self.apply_depth(z, NoiseDraw(None, None, None))
        normal = self._offset()
        return self.apply_depth(z, NoiseDraw(None, normal, self._offset()))

    def apply_depth(self, z: np.ndarray, draw: NoiseDraw) -> np.ndarray:
        """:meth:`depth_mm` with the offsets of ``draw``: a pure function, safe on any thread."""
        if self.params.enabled:
            assert draw.normal is not None and draw.uniform is not None, "depth noise needs a full draw"
            z2 = z * z
            noisy = z + (z2 * np.float32(self._k)) * self._window(self._normal, draw.normal)
            p = z2 * np.float32(self.params.far_dropout / MAX_DEPTH_M**2) + np.float32(self.params.dropout)
            valid = self._window(self._uniform, draw.uniform) >= p
            if self.params.occlusion:
                valid &= ~self._occluded(z)
            z = noisy
        else:
            valid = np.ones(z.shape, bool)
        valid &= (z >= MIN_DEPTH_M) & (z <= MAX_DEPTH_M)
        mm = (z * np.float32(1000.0) + np.float32(0.5)).astype(np.uint16)
        mm *= valid
        return mm

    def _occluded(self, z: np.ndarray) -> np.ndarray:
        """Pixels hidden from the right-hand imager by something nearer to their right.

        Pixel u with disparity d(u) lands at u - d(u) in the other image; it is hidden if
        some pixel further right lands further left, i.e. if the running minimum of
        (u' - d(u')) over u' > u is below u - d(u).
        """
        x_other = self._cols - np.float32(self._fb_px) / z
        # Running minimum from the right, computed down the rows of the transpose (faster).
        right_min = np.minimum.accumulate(x_other.T[::-1], axis=0)[::-1].T
        hidden = np.zeros(z.shape, dtype=bool)
        hidden[:, :-1] = right_min[:, 1:] < x_other[:, :-1] - 0.5
        return hidden

    def color(self, rgb: np.ndarray) -> np.ndarray:
        """uint8 RGB with sensor noise (or unchanged when noise is off); draws now."""
        return self.apply_color(rgb, NoiseDraw(self._offset() if self._color_on else None, None, None))

    def apply_color(self, rgb: np.ndarray, draw: NoiseDraw) -> np.ndarray:
        """:meth:`color` with the offset of ``draw``: a pure function, safe on any thread."""
        if not self._color_on:
            return rgb
        assert draw.color is not None, "color noise needs a draw"
        noisy = rgb.astype(np.int16) + self._window(self._color, draw.color)
        out: np.ndarray = np.clip(noisy, 0, 255).astype(np.uint8)
        return out
