"""Scene lighting: a per-world plan (bright, dim, dark, colored) that changes with sim time.

Lighting is a pure function of (plan, sim time), so two runs of the same world look the
same frame for frame. It only matters for rendering, so the world applies it just before
a capture. Shadows are off (speed), so lights never need line of sight.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass

import numpy as np

LIGHTING_KINDS = ("bright", "dim", "dark", "colored")

_FLICKER_HZ = 10.0
_FLICKER_STEPS = 6000


@dataclass
class LightingPlan:
    """How bright each light is, and how that drifts, flickers or shifts hue over time."""

    kind: str
    ambient: float
    head_diffuse: float
    base: np.ndarray  # (n, 3) diffuse colour at t = 0
    period_s: np.ndarray  # (n,) slow intensity modulation period
    phase: np.ndarray  # (n,)
    depth: float  # relative amplitude of the slow modulation
    flicker: np.ndarray | None  # (_FLICKER_STEPS, n) multipliers, looped
    hue_rate: float  # hue turns per second for colored plans (0 = fixed colour)

    def at(self, t: float) -> tuple[np.ndarray, float, float]:
        """Diffuse colours (n, 3), ambient and headlight diffuse at sim time ``t``."""
        gain = 1.0 + self.depth * np.sin(2 * math.pi * t / self.period_s + self.phase)
        diffuse = self.base * gain[:, None]
        if self.flicker is not None:
            diffuse = diffuse * self.flicker[int(t * _FLICKER_HZ) % _FLICKER_STEPS][:, None]
        if self.hue_rate:
            diffuse = _shift_hue(diffuse, self.hue_rate * t)
        ambient = self.ambient * (1.0 + 0.5 * self.depth * math.sin(2 * math.pi * t / 97.0))
        return np.clip(diffuse, 0.0, 1.0), ambient, self.head_diffuse


def plan_lighting(kind: str, n_lights: int, rng: np.random.Generator, *, steady: bool = False) -> LightingPlan:
    """A lighting plan of ``kind`` for ``n_lights`` ceiling lights; ``steady`` freezes it."""
    if kind not in LIGHTING_KINDS:
        raise ValueError(f"unknown lighting {kind!r}; known: {LIGHTING_KINDS}")
    n = n_lights
    period = rng.uniform(20.0, 90.0, n)
    phase = rng.uniform(0.0, 2 * math.pi, n)
    warm = rng.uniform(-0.06, 0.06, (n, 1)) * np.array([[1.0, 0.0, -1.0]])
    flicker = None
    hue_rate = 0.0
    if kind == "bright":
        base = np.clip(rng.uniform(0.55, 0.75, (n, 1)) + warm, 0, 1) * np.ones((1, 3))
        ambient, head, depth = rng.uniform(0.4, 0.5), 0.3, 0.08
    elif kind == "dim":
        base = np.clip(rng.uniform(0.3, 0.4, (n, 1)) + warm, 0, 1) * np.ones((1, 3))
        ambient, head, depth = rng.uniform(0.18, 0.25), 0.15, 0.25
    elif kind == "dark":
        base = np.array([_hsv(rng.uniform(), 0.6, rng.uniform(0.25, 0.4)) for _ in range(n)])
        ambient, head, depth = rng.uniform(0.05, 0.08), 0.06, 0.35
        flicker = np.where(rng.uniform(size=(_FLICKER_STEPS, n)) < 0.03, rng.uniform(0.1, 0.5), 1.0)
    else:  # colored
        base = np.array([_hsv(rng.uniform(), rng.uniform(0.4, 0.8), rng.uniform(0.5, 0.7)) for _ in range(n)])
        ambient, head, depth = rng.uniform(0.25, 0.35), 0.2, 0.15
        hue_rate = float(rng.uniform(0.003, 0.01))
    if steady:
        depth, flicker, hue_rate = 0.0, None, 0.0
    return LightingPlan(kind, float(ambient), head, np.asarray(base, float).reshape(n, 3),
                        period, phase, depth, flicker, hue_rate)


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    return colorsys.hsv_to_rgb(h % 1.0, s, v)


def _shift_hue(rgb: np.ndarray, turns: float) -> np.ndarray:
    """Rotate the hue of each row of ``rgb`` by ``turns`` of a full circle."""
    out = np.empty_like(rgb)
    for i, (r, g, b) in enumerate(rgb):
        h, s, v = colorsys.rgb_to_hsv(r, g, b)
        out[i] = colorsys.hsv_to_rgb((h + turns) % 1.0, s, v)
    return out
