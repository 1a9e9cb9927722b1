"""Named, versioned closed-loop benchmark suites: fixed held-out (world, seed) pairs.

A suite pins everything that decides an episode: the (world, seed) pairs, the sim seconds of
each, the loop rate, the autopilot latency, the take-over rule and camera noise. Every driver,
the expert included, drives exactly these episodes, so figures from two runs of the same
suite version are comparable. Changing any of it means a new ``version``.

Seeds start at :data:`HELD_OUT_SEED0` (1000); recording and DAgger roll-outs use seeds below
that (:data:`TRAINING_SEED_MAX`), so a suite episode is never a training episode.

- ``standard`` (v1): office (people walking, one approaching the robot), corridor (people
  patrolling both ways, bright/dim/dark), crowd (eight people) and dark_hall (dark, flickering
  coloured light), 8 seeds each, 100 s per episode: 32 episodes, 3,200 s and at most 320 m of
  driving per driver at 0.1 m/s (at least 300 m unless take-overs eat more than 200 s).
- ``quick`` (v1): one 10 s episode in each of office, crowd and dark_hall, for CI and smoke
  tests (3 m per driver: it says whether the pipeline works, not how well a model drives).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

HELD_OUT_SEED0 = 1000
TRAINING_SEED_MAX = 999
"""Training roll-outs (DAgger, recording) use seeds 0..999; suites use seeds >= 1000."""


@dataclass(frozen=True)
class Suite:
    """One suite version: its episodes and the fixed settings they are driven with."""

    name: str
    version: int
    pairs: tuple[tuple[str, int], ...]
    seconds: float
    rate_hz: float = 30.0
    delay_ticks: int = 1
    takeover_s: float = 3.0
    noise: bool = True
    description: str = ""

    @property
    def tag(self) -> str:
        """``name@vN``: what session metadata and reports record."""
        return f"{self.name}@v{self.version}"

    @property
    def worlds(self) -> list[str]:
        return sorted({w for w, _ in self.pairs})

    def nominal_m(self, speed: float = 0.1) -> float:
        """Distance per driver if it drove every second at ``speed`` (no take-overs)."""
        return len(self.pairs) * self.seconds * speed

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["pairs"] = [list(p) for p in self.pairs]
        return {**d, "tag": self.tag, "worlds": self.worlds, "nominal_m": self.nominal_m()}


def _grid(worlds: tuple[str, ...], seeds: range) -> tuple[tuple[str, int], ...]:
    """Seeds outer, worlds inner, so a suite cut short still covers every world."""
    return tuple((w, s) for s in seeds for w in worlds)


SUITES: dict[str, Suite] = {
    "standard": Suite(
        "standard", 1, _grid(("office", "corridor", "crowd", "dark_hall"), range(HELD_OUT_SEED0, HELD_OUT_SEED0 + 8)), 100.0,
        description="4 world kinds (people in all, one dark) x 8 held-out seeds x 100 s: 320 m nominal per driver"),
    "quick": Suite(
        "quick", 1, _grid(("office", "crowd", "dark_hall"), range(HELD_OUT_SEED0, HELD_OUT_SEED0 + 1)), 10.0,
        description="3 world kinds x 1 held-out seed x 10 s: a smoke test, 3 m nominal per driver"),
}


def get_suite(name: str) -> Suite:
    """The suite called ``name``; a clear error naming the known ones otherwise."""
    try:
        return SUITES[name]
    except KeyError:
        raise ValueError(f"unknown suite {name!r}; known: {sorted(SUITES)}") from None


def check_held_out(suite: Suite, training: set[tuple[str, int]]) -> None:
    """Refuse to score a run on episodes it was trained on."""
    seen = sorted(set(suite.pairs) & training)
    if seen:
        raise ValueError(f"suite {suite.tag} is not held out for this run: it was trained on {seen[:5]}")
