"""A world's layout as plain data, and exact 2D geometry on it.

A :class:`Layout` is what a preset generator produces and what the MJCF writer and the
expert driver both read: walls and static obstacles as footprints on the floor (oriented
rectangles and circles), the people's starting points, the materials and the lights. The
signed-distance queries here are the "privileged geometry" of the simulator: exact, cheap
(numpy, no physics, no rendering) and independent of the camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from robot_agent.sim.lighting import LightingPlan


@dataclass(frozen=True)
class Material:
    """A MuJoCo material with a builtin texture: ``checker``, ``gradient`` or ``flat``."""

    name: str
    builtin: str
    rgb1: tuple[float, float, float]
    rgb2: tuple[float, float, float]
    repeat: float = 1.0
    specular: float = 0.2


@dataclass(frozen=True)
class Shape:
    """A static solid standing on the floor.

    ``kind`` is ``box`` (size = half extents hx, hy, hz), ``cylinder`` (radius, half
    height), ``sphere`` (radius) or ``capsule`` (radius, half length of the straight part,
    upright). ``yaw`` only matters for boxes. Walls are boxes with ``wall=True``.
    """

    kind: str
    x: float
    y: float
    size: tuple[float, ...]
    material: str
    yaw: float = 0.0
    wall: bool = False

    @property
    def height(self) -> float:
        """Top of the solid above the floor."""
        if self.kind == "box":
            return 2 * self.size[2]
        if self.kind == "cylinder":
            return 2 * self.size[1]
        if self.kind == "sphere":
            return 2 * self.size[0]
        return 2 * (self.size[0] + self.size[1])


@dataclass(frozen=True)
class PersonSpec:
    """A walking person: start point, walking speed and behaviour.

    ``mode`` is ``wander`` (random visible goals), ``approach`` (now and then walks
    towards the robot) or ``patrol`` (follows ``route`` in a loop).
    """

    x: float
    y: float
    speed: float
    mode: str
    shirt: tuple[float, float, float]
    route: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class Light:
    """A ceiling spot light; its colour over time comes from the layout's LightingPlan."""

    pos: tuple[float, float, float]
    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    spot_cutoff: float = 75.0


@dataclass
class Layout:
    """Everything needed to build one world. Bounds are the walkable rectangle."""

    preset: str
    seed: int
    bounds: tuple[float, float, float, float]
    ceiling: float
    floor_material: str
    materials: list[Material]
    shapes: list[Shape]
    people: list[PersonSpec]
    lights: list[Light]
    lighting: LightingPlan
    spawn: tuple[float, float, float]
    _arrays: tuple[np.ndarray, ...] | None = field(default=None, repr=False)

    def _geometry(self) -> tuple[np.ndarray, ...]:
        """Footprints as arrays: box centres, rotations, half extents; circle centres, radii."""
        if self._arrays is None:
            boxes = [s for s in self.shapes if s.kind == "box"]
            circles = [s for s in self.shapes if s.kind != "box"]
            bc = np.array([(s.x, s.y) for s in boxes], float).reshape(-1, 2)
            byaw = np.array([s.yaw for s in boxes], float)
            bh = np.array([s.size[:2] for s in boxes], float).reshape(-1, 2)
            cc = np.array([(s.x, s.y) for s in circles], float).reshape(-1, 2)
            cr = np.array([s.size[0] for s in circles], float)
            self._arrays = (bc, np.cos(byaw), np.sin(byaw), bh, cc, cr)
        return self._arrays

    def invalidate(self) -> None:
        """Forget cached footprint arrays after ``shapes`` changed."""
        self._arrays = None

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (m) from each of ``points`` (N, 2) to the nearest static solid.

        Negative inside a solid. Everything is treated as a prism, which is exact for the
        upright shapes used here at the robot's height.
        """
        p = np.asarray(points, float).reshape(-1, 2)
        best = np.full(len(p), np.inf)
        bc, cos, sin, bh, cc, cr = self._geometry()
        if len(bc):
            d = p[:, None, :] - bc[None, :, :]
            lx = d[..., 0] * cos + d[..., 1] * sin
            ly = -d[..., 0] * sin + d[..., 1] * cos
            qx, qy = np.abs(lx) - bh[:, 0], np.abs(ly) - bh[:, 1]
            outside = np.hypot(np.maximum(qx, 0), np.maximum(qy, 0))
            inside = np.minimum(np.maximum(qx, qy), 0)
            best = np.minimum(best, (outside + inside).min(axis=1))
        if len(cc):
            d = np.linalg.norm(p[:, None, :] - cc[None, :, :], axis=2) - cr
            best = np.minimum(best, d.min(axis=1))
        return best

    def segment_clear(self, a: tuple[float, float], b: tuple[float, float], clearance: float) -> bool:
        """True if a disc of radius ``clearance`` can slide from ``a`` to ``b`` untouched."""
        n = max(2, int(math.dist(a, b) / 0.1) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        pts = np.asarray(a) * (1 - t) + np.asarray(b) * t
        return bool((self.sdf(pts) > clearance).all())

    def free_point(self, rng: np.random.Generator, clearance: float, tries: int = 500,
                   avoid: list[tuple[float, float, float]] | None = None) -> tuple[float, float]:
        """A random point at least ``clearance`` from every solid and from ``avoid`` discs.

        ``avoid`` holds (x, y, radius) keep-out discs, e.g. other people or the robot.
        """
        x0, x1, y0, y1 = self.bounds
        for _ in range(tries):
            x, y = rng.uniform(x0 + clearance, x1 - clearance), rng.uniform(y0 + clearance, y1 - clearance)
            if self.sdf(np.array([[x, y]]))[0] < clearance:
                continue
            if avoid and any(math.hypot(x - ax, y - ay) < r for ax, ay, r in avoid):
                continue
            return float(x), float(y)
        raise RuntimeError(f"no free point with clearance {clearance} in {self.preset}")

    def ray_free_length(self, x: float, y: float, yaw: float, clearance: float, max_len: float = 5.0) -> float:
        """How far a disc of radius ``clearance`` can travel straight along ``yaw``."""
        s = np.arange(0.0, max_len, 0.05)
        pts = np.stack([x + s * math.cos(yaw), y + s * math.sin(yaw)], axis=1)
        bad = np.nonzero(self.sdf(pts) <= clearance)[0]
        return float(s[bad[0]]) if len(bad) else max_len
