"""An expert driver for the sim: steers around obstacles with privileged geometry.

It plays the human operator of the paper: constant 0.1 m/s forward, steering quantized
to {-0.3, ..., 0.3} rad/s. Each call it looks at the world as it really is (exact wall and
obstacle footprints from the layout, people's positions and velocities), rolls every
steering level forward as a circular arc, and scores each by how long it stays clear,
how much room it leaves, and where it leads. To look human it acts on what it saw
``reaction_delay_s`` ago, sometimes keeps a level a little longer before switching, and
now and then drifts to a neighbouring level for a moment (``noise``).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from robot_agent.safety import STEERING_LEVELS
from robot_agent.sim.mjcf import PERSON_RADIUS
from robot_agent.sim.robot import CHASSIS_RADIUS
from robot_agent.sim.world import SimWorld

LINEAR = 0.1
"""Forward speed (m/s): always the same, as in the paper's data collection."""
LEVELS = STEERING_LEVELS
"""The quantized angular velocities (rad/s)."""

HORIZON_S = 10.0
STEP_S = 0.25
MARGIN_M = 0.06
"""Clearance below which an arc point counts as a hit."""
LOOKAHEAD_M = 3.0
PEOPLE_PREDICT_S = 2.0


class ExpertDriver:
    """Decides the angular velocity for each tick of a :class:`SimWorld` run."""

    def __init__(self, world: SimWorld, *, reaction_delay_s: float = 0.25, noise: float = 0.1,
                 seed: int = 0) -> None:
        self.world = world
        self.reaction_delay_s = float(reaction_delay_s)
        self.noise = float(noise)
        self.rng = np.random.default_rng([seed, 0xE7])
        self._levels = np.array(LEVELS)
        self._t = np.arange(STEP_S, HORIZON_S + 1e-9, STEP_S)
        self._ray = np.arange(0.0, LOOKAHEAD_M + 1e-9, 0.1)
        self._seen: deque[tuple[float, float]] = deque()
        self._planned = 0.0
        self._released = 0.0
        self._out = 0.0
        self._pending: float | None = None
        self._switch_at = -math.inf
        self._wobble_until = -math.inf
        self._wobble = 0.0
        self._last_t = -math.inf
        self._observed_t: float | None = None

    def observe(self, t_s: float) -> float:
        """The best level for the world at time ``t_s`` (no delay, no noise), planned once per time.

        Both the label of a capture and the driving decision at that tick read this, so the
        expert plans once per tick whether it drives, labels, or both.
        """
        if self._observed_t != t_s:
            self._planned = self.plan(self._planned)
            self._observed_t = t_s
        return self._planned

    def decide(self, t_s: float) -> float:
        """The angular velocity (rad/s, one of :data:`LEVELS`) to apply at time ``t_s``."""
        if t_s < self._last_t:  # time went backwards: a new run
            self._seen.clear()
        dt = 0.0 if self._last_t == -math.inf or t_s < self._last_t else t_s - self._last_t
        self._last_t = t_s
        self._seen.append((t_s, self.observe(t_s)))
        while self._seen and self._seen[0][0] <= t_s - self.reaction_delay_s + 1e-9:
            self._released = self._seen.popleft()[1]
        return self._humanize(t_s, dt, self._released)

    # --- perception and planning -----------------------------------------------------
    def plan(self, previous: float = 0.0) -> float:
        """The best level for the world as it is now (no delay, no noise)."""
        x, y, yaw = self.world.pose()
        w = self._levels[:, None]
        t = self._t[None, :]
        heading = yaw + w * t
        safe_w = np.where(np.abs(w) < 1e-9, 1.0, w)
        ax = np.where(np.abs(w) < 1e-9, x + LINEAR * t * math.cos(yaw),
                      x + LINEAR / safe_w * (np.sin(heading) - math.sin(yaw)))
        ay = np.where(np.abs(w) < 1e-9, y + LINEAR * t * math.sin(yaw),
                      y - LINEAR / safe_w * (np.cos(heading) - math.cos(yaw)))
        # From each arc's end, a ray along its final heading: where the arc leads.
        end_yaw = heading[:, -1:]
        rx = ax[:, -1:] + self._ray[None, :] * np.cos(end_yaw)
        ry = ay[:, -1:] + self._ray[None, :] * np.sin(end_yaw)
        n_arc = ax.size
        pts = np.concatenate([np.stack([ax.ravel(), ay.ravel()], 1), np.stack([rx.ravel(), ry.ravel()], 1)])
        clear = self.world.layout.sdf(pts) - CHASSIS_RADIUS
        arc_clear = clear[:n_arc].reshape(ax.shape)
        ray_clear = clear[n_arc:].reshape(rx.shape)
        arc_clear = np.minimum(arc_clear, self._people_clearance(ax, ay))
        hit = arc_clear < MARGIN_M
        free_steps = np.where(hit.any(axis=1), hit.argmax(axis=1), hit.shape[1])
        free_frac = free_steps / hit.shape[1]
        ray_hit = ray_clear < MARGIN_M
        lead = np.where(ray_hit.any(axis=1), ray_hit.argmax(axis=1), ray_hit.shape[1]) / ray_hit.shape[1]
        lead = np.where(free_steps == hit.shape[1], lead, 0.0)
        room = np.clip(arc_clear[:, : int(4.0 / STEP_S)].min(axis=1), 0.0, 0.6) / 0.6
        turn = np.abs(self._levels) / 0.3
        change = np.abs(self._levels - previous) / 0.3
        score = 4.0 * free_frac + 1.0 * lead + 0.8 * room - 0.25 * turn - 0.3 * change
        return float(self._levels[int(np.argmax(score))])

    def _people_clearance(self, ax: np.ndarray, ay: np.ndarray) -> np.ndarray:
        """Clearance of arc points to people, moving at constant velocity for a while."""
        pos, vel = self.world.people_state()
        if not len(pos):
            return np.full(ax.shape, np.inf)
        tp = np.minimum(self._t, PEOPLE_PREDICT_S)[None, :, None]
        px = pos[None, None, :, 0] + vel[None, None, :, 0] * tp
        py = pos[None, None, :, 1] + vel[None, None, :, 1] * tp
        d = np.hypot(ax[..., None] - px, ay[..., None] - py) - PERSON_RADIUS - CHASSIS_RADIUS
        nearest: np.ndarray = d.min(axis=2)
        return nearest

    # --- human imperfection ----------------------------------------------------------
    def _humanize(self, t: float, dt: float, target: float) -> float:
        """Late switches and brief drifts to a neighbouring level, at a rate set by ``noise``."""
        if self.noise > 0 and t >= self._wobble_until and self.rng.random() < self.noise * 0.5 * dt:
            self._wobble = float(self.rng.choice([-0.1, 0.1]))
            self._wobble_until = t + float(self.rng.uniform(0.3, 1.0))
        if target != self._out:
            if target != self._pending:
                self._pending = target
                late = self.noise > 0 and self.rng.random() < self.noise
                self._switch_at = t + (float(self.rng.uniform(0.15, 0.5)) if late else 0.0)
            if t >= self._switch_at:
                self._out, self._pending = target, None
        else:
            self._pending = None
        out = self._out
        if t < self._wobble_until:
            out = min(max(out + self._wobble, LEVELS[0]), LEVELS[-1])
        return round(out, 1)
