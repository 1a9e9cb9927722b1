"""Procedural, seeded indoor worlds: rooms, corridors, obstacles, people and lights.

Each preset is a function ``(rng) -> Layout`` registered in :data:`PRESETS`. The same preset
and seed always give the same layout. Free-standing obstacles keep at least
:data:`MIN_GAP` to everything else, so the slow robot (0.1 m/s, turning radius 0.33 m)
always has a way around them.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from robot_agent.sim.builder import WorldBuilder
from robot_agent.sim.layout import Layout

MIN_GAP = 1.1
"""Clearance between free-standing obstacles: robot diameter plus room to turn."""


def empty_room(rng: np.random.Generator) -> Layout:
    """A plain 6 x 6 m box room, no obstacles, no people, steady bright light; spawn at the
    centre facing +x (the wall's inner face is at x = 3). Seed only changes the colours."""
    b = WorldBuilder("empty_room", rng, (-3.0, 3.0, -3.0, 3.0), ceiling=2.6)
    b.outer_walls()
    b.lighting("bright", steady=True)
    return b.finish(spawn=(0.0, 0.0, 0.0))


def office(rng: np.random.Generator) -> Layout:
    """A 9 x 7 m office split by a partition with a door: desks, cabinets, chairs, plants,
    bins, a couple of people (one of whom walks up to the robot)."""
    b = WorldBuilder("office", rng, (-4.5, 4.5, -3.5, 3.5), ceiling=2.7)
    b.outer_walls()
    b.partition(axis="x", at=rng.uniform(-0.5, 1.0), door_width=1.6)
    b.against_walls(6, depth=(0.4, 0.6), length=(0.8, 1.6), height=(0.8, 1.9))
    b.scatter("box", 3, size=((0.6, 0.8), (0.3, 0.4), (0.36, 0.38)))  # desks
    b.scatter("cylinder", 3, size=((0.2, 0.28), (0.4, 0.5)))  # chairs, bins
    b.scatter("sphere", 1, size=((0.25, 0.35),))  # a big exercise ball
    b.people(1, "wander", speed=(0.25, 0.4))
    b.people(1, "approach", speed=(0.25, 0.35))
    b.lighting(rng.choice(["bright", "dim"]))
    return b.finish()


def corridor(rng: np.random.Generator) -> Layout:
    """A rectangular ring corridor 2 m wide around a 8 x 4 m block, with bins and boxes
    along the walls and people patrolling the loop in both directions."""
    w = 2.0
    b = WorldBuilder("corridor", rng, (-6.0, 6.0, -4.0, 4.0), ceiling=2.5)
    b.outer_walls()
    b.block(-6.0 + w, 6.0 - w, -4.0 + w, 4.0 - w)
    b.along_walls(5, radius=(0.15, 0.25))
    loop = [(-5.0, -3.0), (5.0, -3.0), (5.0, 3.0), (-5.0, 3.0)]
    b.patrol(loop, speed=(0.3, 0.45))
    b.patrol(loop[::-1], speed=(0.3, 0.45))
    b.lighting(rng.choice(["bright", "dim", "dark"]))
    return b.finish()


def warehouse(rng: np.random.Generator) -> Layout:
    """A 16 x 12 m hall with rows of tall shelves, aisles 2.4 m wide, pallets and pillars,
    and workers walking the aisles."""
    b = WorldBuilder("warehouse", rng, (-8.0, 8.0, -6.0, 6.0), ceiling=5.0)
    b.outer_walls(height=5.0)
    for y in (-3.6, 0.0, 3.6):
        x0 = rng.uniform(-5.5, -4.5)
        b.add("box", x0 + 2.2, y, (2.0, 0.4, rng.uniform(0.9, 1.2)), b.object_material())
        b.add("box", -x0 - 2.2, y, (2.0, 0.4, rng.uniform(0.9, 1.2)), b.object_material())
    b.scatter("box", 4, size=((0.5, 0.6), (0.4, 0.5), (0.3, 0.6)))  # pallets with goods
    b.scatter("cylinder", 3, size=((0.15, 0.2), (2.5, 2.5)))  # pillars
    b.people(2, "wander", speed=(0.3, 0.5))
    b.people(1, "approach", speed=(0.3, 0.4))
    b.lighting(rng.choice(["bright", "dim"]))
    return b.finish()


def apartment(rng: np.random.Generator) -> Layout:
    """A 10 x 8 m flat of four rooms joined by 1.4 m doorways: sofas, tables, balls,
    shelves, warm dim or colored light, one person at home."""
    b = WorldBuilder("apartment", rng, (-5.0, 5.0, -4.0, 4.0), ceiling=2.5)
    b.outer_walls()
    b.partition(axis="x", at=rng.uniform(-0.8, 0.8), door_width=1.4, doors=2)
    b.partition(axis="y", at=rng.uniform(-0.5, 0.5), door_width=1.4, doors=2)
    b.against_walls(5, depth=(0.35, 0.9), length=(0.8, 2.0), height=(0.6, 1.8))
    b.scatter("cylinder", 2, size=((0.3, 0.5), (0.37, 0.4)))  # round tables
    b.scatter("sphere", 2, size=((0.12, 0.25),))  # balls
    b.scatter("capsule", 1, size=((0.12, 0.15), (0.3, 0.4)))  # a standing lamp
    b.people(1, "approach", speed=(0.25, 0.35))
    b.lighting(rng.choice(["dim", "colored"]))
    return b.finish()


def crowd(rng: np.random.Generator) -> Layout:
    """A 12 x 12 m open hall with a few pillars and eight people, half of them walking
    towards the robot now and then."""
    b = WorldBuilder("crowd", rng, (-6.0, 6.0, -6.0, 6.0), ceiling=3.5)
    b.outer_walls(height=3.5)
    b.scatter("cylinder", 3, size=((0.2, 0.3), (1.75, 1.75)))
    b.scatter("box", 2, size=((0.3, 0.6), (0.3, 0.6), (0.4, 0.6)))
    b.people(4, "wander", speed=(0.25, 0.45))
    b.people(4, "approach", speed=(0.25, 0.35))
    b.lighting(rng.choice(["bright", "colored"]))
    return b.finish()


def dark_hall(rng: np.random.Generator) -> Layout:
    """A 12 x 10 m hall lit by a few weak colored, flickering lights: pillars, crates,
    drums, two people."""
    b = WorldBuilder("dark_hall", rng, (-6.0, 6.0, -5.0, 5.0), ceiling=4.0)
    b.outer_walls(height=4.0)
    b.scatter("cylinder", 4, size=((0.2, 0.35), (2.0, 2.0)))
    b.scatter("box", 4, size=((0.3, 0.6), (0.3, 0.6), (0.3, 0.7)))
    b.scatter("cylinder", 2, size=((0.25, 0.3), (0.45, 0.45)))  # drums
    b.people(1, "wander", speed=(0.25, 0.4))
    b.people(1, "approach", speed=(0.25, 0.35))
    b.lighting("dark")
    return b.finish()


PRESETS: dict[str, Callable[[np.random.Generator], Layout]] = {
    f.__name__: f for f in (empty_room, office, corridor, warehouse, apartment, crowd, dark_hall)
}


def make_layout(preset: str, seed: int) -> Layout:
    """The layout of ``preset`` for ``seed``; deterministic."""
    try:
        gen = PRESETS[preset]
    except KeyError:
        raise ValueError(f"unknown world preset {preset!r}; known: {sorted(PRESETS)}") from None
    layout = gen(np.random.default_rng([seed, _stable_hash(preset)]))
    layout.seed = seed
    return layout


def _stable_hash(text: str) -> int:
    """A process-independent hash (Python's ``hash`` of a str is salted per process)."""
    return int.from_bytes(text.encode()[:8].ljust(8, b"\0"), "little") % (2**31)
