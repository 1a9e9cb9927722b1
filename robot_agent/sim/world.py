"""SimWorld: one MuJoCo world with the robot in it, stepped by the agent loop.

The world owns the physics (model, data), the people, the lighting and the clock. The
camera and drive backends are thin views onto it. Time only moves in :meth:`advance`,
so the agent loop decides whether to pace it to the wall clock or run it flat out.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from robot_agent.sim.layout import Layout
from robot_agent.sim.mjcf import layout_to_mjcf
from robot_agent.sim.people import PLAN_PERIOD_S, Crowd
from robot_agent.sim.presets import make_layout
from robot_agent.sim.render import RGBDRenderer, load_mujoco
from robot_agent.sim.robot import CAMERA_NAME, CHASSIS_GEOMS, ROBOT_BODY, wheel_speeds

STUCK_AFTER_S = 1.0
"""Commanded forward but barely moving for this long counts as stuck."""
COLLISION_GAP_S = 0.1
"""A contact counts as a new collision only after this long without any contact."""


class SimWorld:
    """A seeded world: same preset, seed and commands give the same poses and images."""

    def __init__(self, preset: str = "office", seed: int = 0, *, width: int = 240, height: int = 240,
                 realtime: bool = True, start_wall_ns: int | None = None) -> None:
        mj = load_mujoco()
        self._mj = mj
        self.preset, self.seed, self.realtime = preset, seed, realtime
        self.width, self.height = width, height
        self.layout: Layout = make_layout(preset, seed)
        self.model = mj.MjModel.from_xml_string(layout_to_mjcf(self.layout, width, height))
        self.data = mj.MjData(self.model)
        self.start_wall_ns = time.time_ns() if start_wall_ns is None else int(start_wall_ns)
        self.crowd = Crowd(self.layout, seed)
        self._chassis = np.array([mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_GEOM, g) for g in CHASSIS_GEOMS])
        self._is_chassis = np.zeros(self.model.ngeom, bool)
        self._is_chassis[self._chassis] = True
        self.robot_body = mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_BODY, ROBOT_BODY)
        self._person_mocap = np.array([self.model.body_mocapid[mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_BODY,
                                                                          f"person{i}")]
                                       for i in range(len(self.crowd))], int)
        self._light_ids = np.arange(self.model.nlight)
        self._renderer: RGBDRenderer | None = None
        self._target_time = 0.0
        self._next_plan = 0.0
        self.command = (0.0, 0.0)
        self.collisions = 0
        self._last_contact_t = -math.inf
        self.collision_time_s = 0.0
        self.last_hit: str | None = None
        self.last_collision: dict[str, Any] | None = None
        """The latest collision's onset: sim time ``t``, the geom ``hit``, the contact point
        ``contact_xy`` and the chassis pose ``pose`` (x, y, yaw) at that instant."""
        self.odometer_m = 0.0
        self._slow_s = 0.0
        mj.mj_forward(self.model, self.data)
        self._last_xy = self.data.xpos[self.robot_body][:2].copy()
        self._last_check = 0.0

    # --- clock and physics -----------------------------------------------------------
    @property
    def sim_time(self) -> float:
        """Seconds of simulated time since the world was built."""
        return float(self.data.time)

    def sim_time_ns(self) -> int:
        """The camera clock mapped to wall time: world start (wall) + sim time."""
        return self.start_wall_ns + int(round(self.data.time * 1e9))

    def set_command(self, linear: float, angular: float) -> None:
        """Set the wheel servo targets for a body twist; physics does the rest."""
        self.command = (float(linear), float(angular))
        self.data.ctrl[:2] = wheel_speeds(linear, angular)

    def advance(self, dt: float) -> None:
        """Step physics by ``dt`` seconds: people move, wheels turn, contacts are counted."""
        if dt <= 0:
            return
        mj, m, d = self._mj, self.model, self.data
        self._target_time += dt
        ts = m.opt.timestep
        while d.time < self._target_time - ts / 2:
            if d.time >= self._next_plan - 1e-9:
                self._every_period()
            if len(self.crowd):
                self.crowd.move(ts)
                d.mocap_pos[self._person_mocap, :2] = self.crowd.pos
            mj.mj_step(m, d)
            if d.ncon and self._is_chassis[d.contact.geom].any():
                name, contact_xy = self._contact()
                if d.time - self._last_contact_t > COLLISION_GAP_S:
                    self.collisions += 1
                    self.last_collision = {"t": float(d.time), "hit": name, "contact_xy": contact_xy, "pose": self.pose()}
                self._last_contact_t = d.time
                self.collision_time_s += ts
                self.last_hit = name

    @property
    def in_collision(self) -> bool:
        """True while the chassis touches something (held for COLLISION_GAP_S)."""
        return bool(self.data.time - self._last_contact_t <= COLLISION_GAP_S)

    def _every_period(self) -> None:
        """Bookkeeping every PLAN_PERIOD_S of sim time: people's plans, odometer, stuck."""
        xy = self.data.xpos[self.robot_body][:2].copy()
        moved = float(np.hypot(*(xy - self._last_xy)))
        elapsed = self.data.time - self._last_check
        self.odometer_m += moved
        slow = self.command[0] > 0.02 and moved < 0.2 * self.command[0] * elapsed
        self._slow_s = self._slow_s + elapsed if slow else 0.0
        self._last_xy, self._last_check = xy, self.data.time
        if len(self.crowd):
            self.crowd.replan_goals(xy)
            self.crowd.plan(xy, PLAN_PERIOD_S)
        self._next_plan = self.data.time + PLAN_PERIOD_S

    def _contact(self) -> tuple[str, tuple[float, float]]:
        """The geom the chassis touches and the contact point (x, y), for the first such contact."""
        mj, d = self._mj, self.data
        for k, (g1, g2) in enumerate(d.contact.geom[: d.ncon]):
            if g1 in self._chassis or g2 in self._chassis:
                other = g2 if g1 in self._chassis else g1
                name = mj.mj_id2name(self.model, mj.mjtObj.mjOBJ_GEOM, int(other)) or str(other)
                return name, (float(d.contact.pos[k][0]), float(d.contact.pos[k][1]))
        return "", (math.nan, math.nan)

    # --- robot state ---------------------------------------------------------------
    def pose(self) -> tuple[float, float, float]:
        """(x, y, yaw) of the chassis in the world frame."""
        x, y = self.data.xpos[self.robot_body][:2]
        w, qx, qy, qz = self.data.xquat[self.robot_body]
        yaw = math.atan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
        return float(x), float(y), float(yaw)

    def set_pose(self, x: float, y: float, yaw: float) -> None:
        """Put the robot at rest at a pose (tests, resets); clears the collision state."""
        d = self.data
        d.qpos[:3] = (x, y, 0.0)
        d.qpos[3:7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        d.qvel[:] = 0.0
        self._mj.mj_forward(self.model, d)
        self._last_contact_t = -math.inf
        self._slow_s = 0.0
        self._last_xy = d.xpos[self.robot_body][:2].copy()

    def velocity(self) -> tuple[float, float]:
        """Measured forward speed (m/s) and yaw rate (rad/s) of the chassis."""
        v = self.data.qvel[:6]
        yaw = self.pose()[2]
        return float(v[0] * math.cos(yaw) + v[1] * math.sin(yaw)), float(v[5])

    @property
    def stuck(self) -> bool:
        """Commanded forward but not getting anywhere for a while (e.g. against a wall)."""
        return self._slow_s >= STUCK_AFTER_S

    def people_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions (P, 2) and velocities (P, 2) of the people: privileged, for the expert."""
        return self.crowd.pos.copy(), self.crowd.vel.copy()

    def info(self) -> dict[str, Any]:
        """A small dict for the agent's state message."""
        return {"preset": self.preset, "seed": self.seed, "sim_time": round(self.sim_time, 4),
                "lighting": self.layout.lighting.kind, "people": len(self.crowd), "realtime": self.realtime}

    # --- rendering -----------------------------------------------------------------
    def render(self) -> tuple[np.ndarray, np.ndarray]:
        """Ideal RGB (uint8) and z-depth (float32 m) from the robot's camera, lit for now."""
        if self._renderer is None:
            self._renderer = RGBDRenderer(self.model, CAMERA_NAME, self.width, self.height)
        self._apply_lighting()
        return self._renderer.render(self.data)

    def warm_up(self) -> None:
        """Open the renderer and render once, discarding the image.

        The first render of a world creates its GL context and compiles its shaders, which
        took about 150 ms of CPU here: done inside the first camera tick, that made a real-time
        loop miss its next three ticks. Rendering changes no physics or random state, so the
        frames after it are the same as without it.
        """
        self.render()

    def _apply_lighting(self) -> None:
        diffuse, ambient, head = self.layout.lighting.at(self.sim_time)
        self.model.light_diffuse[:] = diffuse
        self.model.vis.headlight.ambient[:] = ambient
        self.model.vis.headlight.diffuse[:] = head

    def close(self) -> None:
        """Release the renderer; the world can still step afterwards. Safe to call twice."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
