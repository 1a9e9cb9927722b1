"""A small vocabulary for writing world presets: walls, doors, furniture, people, lights.

Placement is by seeded rejection sampling. A candidate is rejected if it comes closer than
the gap to what is already there, so a preset can never build a trap the robot cannot
turn out of. Whatever cannot be placed after a number of tries is left out; that is
deterministic too.
"""

from __future__ import annotations

import colorsys
import math
from typing import Callable

import numpy as np

from robot_agent.sim.layout import Layout, Light, Material, PersonSpec, Shape
from robot_agent.sim.lighting import plan_lighting
from robot_agent.sim.robot import CHASSIS_RADIUS

WALL_T = 0.1
SPAWN_CLEARANCE = 0.8
PERSON_CLEARANCE = 0.5
PEOPLE_KEEP_OUT = 2.5
_TRIES = 60


class WorldBuilder:
    """Accumulates one layout. Methods add things; :meth:`finish` returns the Layout."""

    def __init__(self, preset: str, rng: np.random.Generator, bounds: tuple[float, float, float, float],
                 ceiling: float) -> None:
        self.preset, self.rng, self.bounds, self.ceiling = preset, rng, bounds, ceiling
        self.shapes: list[Shape] = []
        self.outer: list[Shape] = []
        self.partitions: dict[str, list[float]] = {"x": [], "y": []}
        self.materials = _materials(rng)
        self._people: list[tuple[str, tuple[float, float], tuple[tuple[float, float], ...]]] = []
        self._lighting: tuple[str, bool] = ("bright", False)

    # --- structure -----------------------------------------------------------------
    def add(self, kind: str, x: float, y: float, size: tuple[float, ...], material: str,
            yaw: float = 0.0, wall: bool = False) -> Shape:
        """Add a shape exactly where asked (no clearance check)."""
        shape = Shape(kind, float(x), float(y), tuple(float(s) for s in size), material, float(yaw), wall)
        self.shapes.append(shape)
        return shape

    def _wall(self, x0: float, x1: float, y0: float, y1: float, height: float) -> Shape:
        """An axis-aligned wall box covering [x0, x1] x [y0, y1]."""
        return self.add("box", (x0 + x1) / 2, (y0 + y1) / 2, ((x1 - x0) / 2, (y1 - y0) / 2, height / 2),
                        "wall", wall=True)

    def outer_walls(self, height: float | None = None) -> None:
        """Four walls whose inner faces are the bounds."""
        x0, x1, y0, y1 = self.bounds
        h, t = height or self.ceiling, WALL_T
        self.outer += [self._wall(x0 - t, x0, y0 - t, y1 + t, h), self._wall(x1, x1 + t, y0 - t, y1 + t, h),
                       self._wall(x0, x1, y0 - t, y0, h), self._wall(x0, x1, y1, y1 + t, h)]

    def block(self, x0: float, x1: float, y0: float, y1: float) -> None:
        """A solid block of building (e.g. the core a ring corridor runs around)."""
        self._wall(x0, x1, y0, y1, self.ceiling)

    def partition(self, axis: str, at: float, door_width: float, doors: int = 1) -> None:
        """A wall across the room (``axis="x"``: the line x = at) with door openings.

        Doors are kept clear of wall ends and of crossing partitions, one per section
        between crossings when ``doors`` equals the number of sections.
        """
        x0, x1, y0, y1 = self.bounds
        lo, hi = (y0, y1) if axis == "x" else (x0, x1)
        other = "y" if axis == "x" else "x"
        cuts = sorted([lo, *self.partitions[other], hi])
        sections = list(zip(cuts[:-1], cuts[1:]))
        chosen = sections if doors >= len(sections) else [sections[i] for i in
                                                          self.rng.choice(len(sections), doors, replace=False)]
        gaps = []
        for a, b in chosen:
            margin = 0.6 + door_width / 2
            c = self.rng.uniform(a + margin, b - margin) if b - a > 2 * margin else (a + b) / 2
            gaps.append((c - door_width / 2, c + door_width / 2))
        edges = [lo, *[e for g in sorted(gaps) for e in g], hi]
        for s0, s1 in zip(edges[::2], edges[1::2]):
            if s1 - s0 > 1e-3:
                if axis == "x":
                    self._wall(at - WALL_T / 2, at + WALL_T / 2, s0, s1, self.ceiling)
                else:
                    self._wall(s0, s1, at - WALL_T / 2, at + WALL_T / 2, self.ceiling)
        self.partitions[axis].append(at)

    # --- furniture -----------------------------------------------------------------
    def object_material(self) -> str:
        """One of the six object materials, at random."""
        return f"obj{int(self.rng.integers(0, 6))}"

    def _fits(self, shape: Shape, gap: float, ignore_outer: bool) -> bool:
        """Inside the bounds and at least ``gap`` from every shape (bar outer walls if asked)."""
        others = [s for s in self.shapes if not (ignore_outer and s in self.outer)]
        x0, x1, y0, y1 = self.bounds
        mine = _outline(shape)
        if (mine[:, 0] < x0).any() or (mine[:, 0] > x1).any() or (mine[:, 1] < y0).any() or (mine[:, 1] > y1).any():
            return False
        if not others:
            return True
        if (_temp_layout(others).sdf(mine) < gap).any():
            return False
        theirs = np.concatenate([_outline(s) for s in others])
        return bool((_temp_layout([shape]).sdf(theirs) >= gap).all())

    def _try_add(self, make: Callable[[], Shape], gap: float, ignore_outer: bool) -> None:
        """Draw candidates from ``make`` until one fits; give up after a fixed number of tries."""
        for _ in range(_TRIES):
            shape = make()
            if self._fits(shape, gap, ignore_outer):
                self.shapes.append(shape)
                return

    def scatter(self, kind: str, n: int, size: tuple[tuple[float, float], ...], gap: float = 1.1) -> None:
        """``n`` free-standing solids of ``kind`` with each size component drawn from a range."""
        x0, x1, y0, y1 = self.bounds

        def make() -> Shape:
            dims = tuple(float(self.rng.uniform(a, b)) for a, b in size)
            yaw = float(self.rng.uniform(0, math.pi)) if kind == "box" else 0.0
            return Shape(kind, float(self.rng.uniform(x0, x1)), float(self.rng.uniform(y0, y1)), dims,
                         self.object_material(), yaw)

        for _ in range(n):
            self._try_add(make, gap, ignore_outer=False)

    def against_walls(self, n: int, depth: tuple[float, float], length: tuple[float, float],
                      height: tuple[float, float], gap: float = 1.1) -> None:
        """``n`` cabinets, shelves or sofas with their back to an outer wall."""
        x0, x1, y0, y1 = self.bounds

        def make() -> Shape:
            d, ln, h = (float(self.rng.uniform(*r)) for r in (depth, length, height))
            side = int(self.rng.integers(0, 4))
            if side < 2:
                y = float(self.rng.uniform(y0 + ln / 2, y1 - ln / 2))
                x = x0 + d / 2 + 0.01 if side == 0 else x1 - d / 2 - 0.01
                return Shape("box", x, y, (d / 2, ln / 2, h / 2), self.object_material())
            x = float(self.rng.uniform(x0 + ln / 2, x1 - ln / 2))
            y = y0 + d / 2 + 0.01 if side == 2 else y1 - d / 2 - 0.01
            return Shape("box", x, y, (ln / 2, d / 2, h / 2), self.object_material())

        for _ in range(n):
            self._try_add(make, gap, ignore_outer=True)

    def along_walls(self, n: int, radius: tuple[float, float], gap: float = 1.1) -> None:
        """``n`` bins or drums standing against an outer wall."""
        x0, x1, y0, y1 = self.bounds

        def make() -> Shape:
            r = float(self.rng.uniform(*radius))
            h = float(self.rng.uniform(0.3, 0.5))
            side = int(self.rng.integers(0, 4))
            t = float(self.rng.uniform(0, 1))
            if side < 2:
                x, y = (x0 + r + 0.01) if side == 0 else (x1 - r - 0.01), y0 + r + t * (y1 - y0 - 2 * r)
            else:
                x, y = x0 + r + t * (x1 - x0 - 2 * r), (y0 + r + 0.01) if side == 2 else (y1 - r - 0.01)
            return Shape("cylinder", x, y, (r, h), self.object_material())

        for _ in range(n):
            self._try_add(make, gap, ignore_outer=True)

    # --- people and light ----------------------------------------------------------
    def people(self, n: int, mode: str, speed: tuple[float, float]) -> None:
        """``n`` people of ``mode`` (wander / approach); placed in :meth:`finish`."""
        for _ in range(n):
            self._people.append((mode, speed, ()))

    def patrol(self, route: list[tuple[float, float]], speed: tuple[float, float]) -> None:
        """A person walking ``route`` in a loop."""
        self._people.append(("patrol", speed, tuple(route)))

    def lighting(self, kind: str, steady: bool = False) -> None:
        """The lighting plan kind; ``steady`` freezes it in time (for tests)."""
        self._lighting = (str(kind), steady)

    def finish(self, spawn: tuple[float, float, float] | None = None) -> Layout:
        """Place the robot and the people, hang the lights, and return the layout."""
        kind, steady = self._lighting
        lights = _ceiling_lights(self.bounds, self.ceiling)
        layout = Layout(self.preset, 0, self.bounds, self.ceiling, "floor", self.materials, list(self.shapes),
                        [], lights, plan_lighting(kind, len(lights), self.rng, steady=steady), (0.0, 0.0, 0.0))
        layout.spawn = spawn or self._spawn(layout)
        sx, sy = layout.spawn[:2]
        taken: list[tuple[float, float, float]] = [(sx, sy, PEOPLE_KEEP_OUT)]
        for mode, speed, route in self._people:
            shirt = colorsys.hsv_to_rgb(float(self.rng.uniform()), float(self.rng.uniform(0.3, 0.9)),
                                        float(self.rng.uniform(0.3, 0.9)))
            if route:
                far = [p for p in route if math.hypot(p[0] - sx, p[1] - sy) >= PEOPLE_KEEP_OUT] or list(route)
                x, y = far[int(self.rng.integers(0, len(far)))]
            else:
                x, y = layout.free_point(self.rng, PERSON_CLEARANCE, avoid=taken)
            taken.append((x, y, 1.0))
            layout.people.append(PersonSpec(x, y, float(self.rng.uniform(*speed)), mode, shirt, route))
        return layout

    def _spawn(self, layout: Layout) -> tuple[float, float, float]:
        """A free spot, facing a direction with at least 1.5 m of open floor if there is one."""
        x, y = layout.free_point(self.rng, SPAWN_CLEARANCE)
        yaws = self.rng.uniform(-math.pi, math.pi, 24)
        free = [layout.ray_free_length(x, y, a, CHASSIS_RADIUS + 0.05) for a in yaws]
        open_yaws = [a for a, f in zip(yaws, free) if f >= 1.5]
        return x, y, float(open_yaws[0] if open_yaws else yaws[int(np.argmax(free))])


def _materials(rng: np.random.Generator) -> list[Material]:
    """Floor, wall and six object materials with builtin textures and random colours."""

    def colour(s: tuple[float, float], v: tuple[float, float]) -> tuple[float, float, float]:
        return colorsys.hsv_to_rgb(float(rng.uniform()), float(rng.uniform(*s)), float(rng.uniform(*v)))

    def shade(c: tuple[float, float, float], f: float) -> tuple[float, float, float]:
        return tuple(min(1.0, x * f) for x in c)  # type: ignore[return-value]

    fc = colour((0.1, 0.5), (0.3, 0.7))
    floor_tex = str(rng.choice(["checker", "checker", "gradient", "flat"]))
    mats = [Material("floor", floor_tex, fc, shade(fc, 0.7), repeat=float(rng.uniform(1.0, 3.0)), specular=0.1),
            Material("wall", str(rng.choice(["flat", "gradient"])), colour((0.0, 0.3), (0.6, 0.95)),
                     colour((0.0, 0.3), (0.5, 0.8)), specular=0.05)]
    for i in range(6):
        c = colour((0.3, 1.0), (0.25, 0.95))
        tex = str(rng.choice(["flat", "checker", "gradient"]))
        mats.append(Material(f"obj{i}", tex, c, shade(c, float(rng.uniform(0.3, 0.8))),
                             repeat=float(rng.uniform(2.0, 6.0)), specular=float(rng.uniform(0.0, 0.5))))
    return mats


def _ceiling_lights(bounds: tuple[float, float, float, float], ceiling: float) -> list[Light]:
    """A grid of 2 to 6 spot lights just under the ceiling, about one per 20 m^2."""
    x0, x1, y0, y1 = bounds
    nx = max(1, min(3, round((x1 - x0) / 5)))
    ny = max(1, min(2, round((y1 - y0) / 5)))
    if nx * ny < 2:
        nx = 2
    xs = [x0 + (i + 0.5) * (x1 - x0) / nx for i in range(nx)]
    ys = [y0 + (j + 0.5) * (y1 - y0) / ny for j in range(ny)]
    return [Light((x, y, ceiling - 0.1)) for x in xs for y in ys]


def _outline(shape: Shape) -> np.ndarray:
    """Points on the footprint boundary (and centre), for clearance checks."""
    if shape.kind == "box":
        hx, hy = shape.size[:2]
        n = max(4, int(2 * (hx + hy) / 0.1))
        t = np.linspace(0, 4, n, endpoint=False)
        side, f = t.astype(int), t % 1
        lx = np.select([side == 0, side == 1, side == 2], [-hx + 2 * hx * f, hx + 0 * f, hx - 2 * hx * f], -hx + 0 * f)
        ly = np.select([side == 0, side == 1, side == 2], [-hy + 0 * f, -hy + 2 * hy * f, hy + 0 * f], hy - 2 * hy * f)
        c, s = math.cos(shape.yaw), math.sin(shape.yaw)
        pts = np.stack([shape.x + c * lx - s * ly, shape.y + s * lx + c * ly], axis=1)
    else:
        a = np.linspace(0, 2 * math.pi, 16, endpoint=False)
        r = shape.size[0]
        pts = np.stack([shape.x + r * np.cos(a), shape.y + r * np.sin(a)], axis=1)
    return np.vstack([pts, [[shape.x, shape.y]]])


def _temp_layout(shapes: list[Shape]) -> Layout:
    return Layout("", 0, (0, 0, 0, 0), 0, "", [], shapes, [], [], None, (0, 0, 0))  # type: ignore[arg-type]
