"""An expert driver for the sim: steers around obstacles with privileged geometry.

It plays the human operator of the paper: constant 0.1 m/s forward, steering quantized
to {-0.3, ..., 0.3} rad/s. Each call it looks at the world as it really is (exact wall and
obstacle footprints from the layout, people's positions and velocities), rolls every
steering level forward as a circular arc, and scores each by how long it stays clear,
how much room it leaves, and where it leads. To look human it acts on what it saw
``reaction_delay_s`` ago, sometimes keeps a level a little longer before switching, and
now and then drifts to a neighbouring level for a moment (``noise``).

What it looks at is its ``view``:

- ``"full"`` (the default): the whole layout and every person, wherever they are. Its arcs run
  10 s ahead and a hard turn's arc ends almost behind the robot, so many of its decisions rest on
  geometry that no frame shows.
- ``"camera"``: only what the robot's camera could see at that instant. One ray per degree across
  the camera's horizontal field of view, from the camera's position, finds the nearest static
  surface along each bearing (out to :data:`VIEW_RANGE_M`); people count only where such a ray
  reaches them unoccluded. Anything outside that view is no obstacle, and no open floor either:
  where an arc leads counts only as far as it is seen to be free. Its decision is then a
  function of what one frame shows (plus its own last level), the information a policy that
  reads one frame has; it is the teacher to compare with when asking how much of the gap between
  a learned policy and the expert is the expert's privileged view.
- ``"camera-memory"``: the camera view plus what that view showed over the last
  :data:`MEMORY_S` seconds, kept where it was seen: the static surfaces the robot has just
  passed, as an operator remembers the corner that left the screen. The camera view alone forgets
  a corner once it leaves the frame and then sweeps its flank into it; this view is the teacher
  that does not. People are still seen only where they are now.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from robot_agent.safety import STEERING_LEVELS
from robot_agent.sim.mjcf import PERSON_RADIUS
from robot_agent.sim.robot import CAMERA_FOV_DEG, CAMERA_POS, CHASSIS_RADIUS
from robot_agent.sim.noise import MAX_DEPTH_M
from robot_agent.sim.views import MEMORY_S, VIEWS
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
VIEW_RANGE_M = MAX_DEPTH_M
"""How far the camera view reaches: the simulated depth camera's maximum range."""
VIEW_RAYS_PER_DEG = 1
"""Rays across the camera's field of view: one per degree, about 5 cm apart at 3 m."""


MEMORY_CELL_M = 0.01
"""Remembered surface points closer than this (one per grid cell) are one point: a clearance
changes by at most the cell's diagonal, 1.4 cm, against the planner's 6 cm margin."""

MEMORY_REACH_M = 2.0
"""Remembered points farther from the robot than this are left out: the arcs run 1 m, the room
term counts clearance up to 0.6 m and the chassis adds 0.18 m, so they cannot change an arc's
score; the one term that looks farther, where an arc leads, counts only what is in view now."""

MEMORY_PERIOD_S = 0.25
"""How often the remembered view takes in the current one (sim seconds): the surface moves 2.5 cm
between samples, so denser samples would only repeat points."""


class ExpertDriver:
    """Decides the angular velocity for each tick of a :class:`SimWorld` run."""

    def __init__(self, world: SimWorld, *, reaction_delay_s: float = 0.25, noise: float = 0.1,
                 seed: int = 0, view: str = "full", fov_deg: float = CAMERA_FOV_DEG,
                 memory_s: float | None = None) -> None:
        if view not in VIEWS:
            raise ValueError(f"unknown expert view {view!r}; known: {', '.join(VIEWS)}")
        if not 1.0 <= fov_deg <= 359.0:
            raise ValueError(f"fov_deg must be in [1, 359], not {fov_deg!r}")
        self.world = world
        self.view = view
        self.memory_s = (MEMORY_S if view == "camera-memory" else 0.0) if memory_s is None else float(memory_s)
        """How long a camera view keeps what it saw (s): :data:`MEMORY_S` for ``"camera-memory"``,
        0 for ``"camera"`` unless given; other values ask how much memory a one-frame driver lacks."""
        if not 0.0 <= self.memory_s <= 600.0:
            raise ValueError(f"memory_s must be in [0, 600], not {memory_s!r}")
        self._memory: deque[tuple[float, np.ndarray]] = deque()
        self.fov_deg = float(fov_deg)
        """The camera view's horizontal field of view: the robot's camera's by default; wider
        values ask what a wider camera would let a one-frame driver avoid."""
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
        if self.view != "full":
            surface, people, known = self._camera_view(x, y, yaw, pts)
            surface = self._remember(surface, x, y)
            clear = _distance_to(pts, surface) - CHASSIS_RADIUS
        else:
            clear, people, known = self.world.layout.sdf(pts) - CHASSIS_RADIUS, None, None
        arc_clear = clear[:n_arc].reshape(ax.shape)
        ray_clear = clear[n_arc:].reshape(rx.shape)
        arc_clear = np.minimum(arc_clear, self._people_clearance(ax, ay, people))
        hit = arc_clear < MARGIN_M
        free_steps = np.where(hit.any(axis=1), hit.argmax(axis=1), hit.shape[1])
        free_frac = free_steps / hit.shape[1]
        ray_hit = ray_clear < MARGIN_M
        if known is not None:
            # Where an arc leads counts only as far as it is seen to be free: unseen space is not
            # a hit, but it is no promise either, or every arc leaving the view would look best.
            ray_hit |= ~known[n_arc:].reshape(rx.shape)
        lead = np.where(ray_hit.any(axis=1), ray_hit.argmax(axis=1), ray_hit.shape[1]) / ray_hit.shape[1]
        lead = np.where(free_steps == hit.shape[1], lead, 0.0)
        room = np.clip(arc_clear[:, : int(4.0 / STEP_S)].min(axis=1), 0.0, 0.6) / 0.6
        turn = np.abs(self._levels) / 0.3
        change = np.abs(self._levels - previous) / 0.3
        score = 4.0 * free_frac + 1.0 * lead + 0.8 * room - 0.25 * turn - 0.3 * change
        return float(self._levels[int(np.argmax(score))])

    def _camera_view(self, x: float, y: float, yaw: float,
                     query: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the camera sees from pose (x, y, yaw): surface points, visible people, seen queries.

        Sphere tracing through the layout's signed distance finds each ray's first surface; a
        ray that reaches :data:`VIEW_RANGE_M` sees nothing. A person is visible when some ray
        meets their disc before its surface hit. Returns the static surface points (K, 2), a
        boolean mask of visible people over :meth:`SimWorld.people_state`, and a mask of the
        ``query`` points (N, 2) that lie in the seen free space (inside the field of view, no
        farther than the surface on their bearing).
        """
        cx, cy = x + CAMERA_POS[0] * math.cos(yaw), y + CAMERA_POS[0] * math.sin(yaw)
        half = math.radians(self.fov_deg) / 2
        n_rays = int(round(self.fov_deg * VIEW_RAYS_PER_DEG)) + 1
        bearing = yaw + np.linspace(-half, half, n_rays)
        d = np.stack([np.cos(bearing), np.sin(bearing)], axis=1)
        origin = np.array([cx, cy])
        t = np.zeros(n_rays)
        hit = np.zeros(n_rays, bool)
        for _ in range(64):
            live = ~hit & (t < VIEW_RANGE_M)
            if not live.any():
                break
            step = self.world.layout.sdf(origin + t[live, None] * d[live])
            idx = np.nonzero(live)[0]
            hit[idx[step < 0.005]] = True
            t[idx] += np.maximum(step, 0.005)
        surface = origin + t[hit, None] * d[hit]
        pos, _ = self.world.people_state()
        visible = np.zeros(len(pos), bool)
        if len(pos):
            rel = pos - origin  # (P, 2)
            along = rel @ d.T  # (P, R): distance along each ray to the point nearest the person
            across = np.abs(rel[:, 0:1] * d[None, :, 1] - rel[:, 1:2] * d[None, :, 0])
            reach = np.where(hit, t, VIEW_RANGE_M)[None, :]
            visible = ((across <= PERSON_RADIUS) & (along > 0) & (along - PERSON_RADIUS < reach)).any(axis=1)
        rel_q = query - origin
        angle = np.angle(np.exp(1j * (np.arctan2(rel_q[:, 1], rel_q[:, 0]) - yaw)))
        ray = np.clip(np.rint((angle + half) / (2 * half) * (n_rays - 1)).astype(int), 0, n_rays - 1)
        reach_q = np.where(hit, t, VIEW_RANGE_M)[ray]
        known = (np.abs(angle) <= half) & (np.hypot(rel_q[:, 0], rel_q[:, 1]) <= reach_q)
        return surface, visible, known

    def _remember(self, surface: np.ndarray, x: float, y: float) -> np.ndarray:
        """``surface`` with the surfaces seen over the last :attr:`memory_s` that lie within
        :data:`MEMORY_REACH_M` of the robot at (x, y) (``surface`` alone if 0 s).

        A sample is taken every :data:`MEMORY_PERIOD_S` of sim time; a clock that went backwards
        (a new run in the same world) forgets everything.
        """
        if self.memory_s <= 0:
            return surface
        now = self.world.sim_time
        if self._memory and now < self._memory[-1][0]:
            self._memory.clear()
        if not self._memory or now - self._memory[-1][0] >= MEMORY_PERIOD_S - 1e-9:
            self._memory.append((now, surface))
        while self._memory and self._memory[0][0] < now - self.memory_s - 1e-9:
            self._memory.popleft()
        # The same walls come back in every sample: keep the remembered points within reach, one per
        # MEMORY_CELL_M cell (an original point, not the cell's centre), so the clearance costs
        # what one or two views do rather than twenty.
        # The newest sample may be ``surface`` itself, which is returned whole anyway.
        seen = np.concatenate([s for _, s in self._memory if s is not surface] or [np.zeros((0, 2))])
        seen = seen[np.hypot(seen[:, 0] - x, seen[:, 1] - y) <= MEMORY_REACH_M]
        _, first = np.unique(np.floor(seen / MEMORY_CELL_M).astype(np.int64), axis=0, return_index=True)
        return np.concatenate([surface, seen[np.sort(first)]])

    def _people_clearance(self, ax: np.ndarray, ay: np.ndarray, visible: np.ndarray | None = None) -> np.ndarray:
        """Clearance of arc points to people (only ``visible`` ones if given), moving at constant velocity."""
        pos, vel = self.world.people_state()
        if visible is not None:
            pos, vel = pos[visible], vel[visible]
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


def _distance_to(points: np.ndarray, surface: np.ndarray) -> np.ndarray:
    """Distance from each of ``points`` (N, 2) to the nearest of ``surface`` (K, 2); inf if K is 0."""
    if not len(surface):
        return np.full(len(points), np.inf)
    d2 = ((points[:, None, :] - surface[None, :, :]) ** 2).sum(axis=2)
    nearest: np.ndarray = np.sqrt(d2.min(axis=1))
    return nearest
