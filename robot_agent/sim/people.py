"""People walking through a world: kinematic (mocap) bodies with simple, polite habits.

Each person walks in straight lines between goals it can see, at its own speed, pausing
now and then. ``approach`` people sometimes pick the robot as their goal and stop about a
metre in front of it; everybody stops when the robot is close ahead of them and walks
off elsewhere if it stays there. So people do come at the robot, but they never run it
over: any contact is the robot's doing, as with real people. Behaviour is replanned
every :data:`PLAN_PERIOD_S` of sim time and is deterministic for a seed.
"""

from __future__ import annotations

import math

import numpy as np

from robot_agent.sim.layout import Layout
from robot_agent.sim.mjcf import PERSON_RADIUS

PLAN_PERIOD_S = 0.1
GOAL_CLEARANCE = PERSON_RADIUS + 0.15
COURTESY_M = 1.0
"""A person stops when the robot's centre is this close and ahead of them."""
APPROACH_STOP_M = 1.2


class Crowd:
    """Positions and velocities of all people, and their plans."""

    def __init__(self, layout: Layout, seed: int) -> None:
        self.layout = layout
        self.specs = layout.people
        n = len(self.specs)
        self.rng = np.random.default_rng([seed, 0x9E0])
        self.pos = np.array([(p.x, p.y) for p in self.specs], float).reshape(n, 2)
        self.vel = np.zeros((n, 2))
        self.goal = self.pos.copy()
        self.wait = self.rng.uniform(0.0, 2.0, n)
        self.blocked = np.zeros(n)
        self.route_i = np.zeros(n, int)
        self.chasing = np.zeros(n, bool)

    def __len__(self) -> int:
        return len(self.specs)

    def plan(self, robot_xy: np.ndarray, dt: float) -> None:
        """Choose every person's velocity for the next ``dt`` seconds."""
        self._rel = self.pos[None, :, :] - self.pos[:, None, :]
        self._dist = np.hypot(self._rel[..., 0], self._rel[..., 1])
        for i, spec in enumerate(self.specs):
            self.vel[i] = 0.0
            if self.wait[i] > 0:
                self.wait[i] -= dt
                continue
            to_goal = self.goal[i] - self.pos[i]
            dist = float(np.hypot(*to_goal))
            if self.chasing[i]:
                self.goal[i] = robot_xy
                if math.dist(self.pos[i], robot_xy) < APPROACH_STOP_M:
                    self._arrive(i, pause=(1.5, 3.0))
                    continue
                if not self.layout.segment_clear(tuple(self.pos[i]), tuple(robot_xy), GOAL_CLEARANCE):
                    self._arrive(i, pause=(0.0, 1.0))  # lost sight of the robot: give up
                    continue
            elif dist < 0.15:
                self._arrive(i, pause=(0.0, 2.0))
                continue
            heading = to_goal / max(dist, 1e-9)
            if self._robot_ahead(i, heading, robot_xy) or self._person_ahead(i, heading):
                self.blocked[i] += dt
                if self.blocked[i] > 3.0:
                    self.blocked[i] = 0.0
                    self._new_goal(i, robot_xy, allow_chase=False)
                continue
            self.blocked[i] = 0.0
            self.vel[i] = heading * min(spec.speed, dist / dt)

    def move(self, dt: float) -> None:
        """Advance positions by the planned velocities."""
        self.pos += self.vel * dt

    def _robot_ahead(self, i: int, heading: np.ndarray, robot_xy: np.ndarray) -> bool:
        rel = robot_xy - self.pos[i]
        return bool(np.hypot(*rel) < COURTESY_M and rel @ heading > 0.0)

    def _person_ahead(self, i: int, heading: np.ndarray) -> bool:
        """Yield to someone close ahead; the lower index has right of way to avoid deadlock."""
        d = self._dist[i]
        ahead = (self._rel[i] @ heading) > 0.0
        close = d < 2 * PERSON_RADIUS + 0.3
        first = (np.arange(len(d)) < i) | (d < 2 * PERSON_RADIUS + 0.05)
        close[i] = False
        return bool((close & ahead & first).any())

    def _arrive(self, i: int, pause: tuple[float, float]) -> None:
        self.chasing[i] = False
        self.wait[i] = float(self.rng.uniform(*pause)) if self.rng.uniform() < 0.5 else 0.0
        self.goal[i] = self.pos[i]
        self._next_route_point(i)

    def _next_route_point(self, i: int) -> None:
        route = self.specs[i].route
        if route:
            self.route_i[i] = (self.route_i[i] + 1) % len(route)
            self.goal[i] = route[self.route_i[i]]

    def _new_goal(self, i: int, robot_xy: np.ndarray, allow_chase: bool = True) -> None:
        spec = self.specs[i]
        if spec.route:
            self._next_route_point(i)
            return
        here = tuple(self.pos[i])
        if (allow_chase and spec.mode == "approach" and self.rng.uniform() < 0.6
                and self.layout.segment_clear(here, tuple(robot_xy), GOAL_CLEARANCE)):
            self.chasing[i] = True
            self.goal[i] = robot_xy
            return
        for _ in range(30):
            g = self.layout.free_point(self.rng, GOAL_CLEARANCE, tries=50)
            if math.dist(g, here) > 1.5 and self.layout.segment_clear(here, g, GOAL_CLEARANCE):
                self.goal[i] = g
                return
        self.wait[i] = 1.0

    def replan_goals(self, robot_xy: np.ndarray) -> None:
        """Give a new goal to everyone standing at their goal with nothing to wait for."""
        for i in range(len(self.specs)):
            if self.wait[i] <= 0 and not self.chasing[i] and math.dist(self.goal[i], self.pos[i]) < 0.15:
                self._new_goal(i, robot_xy)
