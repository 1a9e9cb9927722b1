"""The ``sim`` camera and drive: the hardware interface onto one shared :class:`SimWorld`.

Build both with :func:`robot_agent.sim.build_sim`, or through the registry by passing the
same world to both: ``drive = make_drive("sim", preset="office", seed=3)`` then
``camera = make_camera("sim", world=drive.world)``. A camera or drive built without a
world builds its own, which is only useful alone (e.g. a camera test).
"""

from __future__ import annotations

import math
import time
from typing import Any

from robot_agent.hardware.base import Camera, CameraFrame, Drive, DriveStatus, register_camera, register_drive
from robot_agent.protocol import Intrinsics
from robot_agent.sim.noise import NoiseParams, SensorNoise
from robot_agent.sim.robot import CAMERA_FOV_DEG
from robot_agent.sim.world import SimWorld


def _world(world: SimWorld | None, kw: dict[str, Any]) -> SimWorld:
    return world if world is not None else SimWorld(**kw)


@register_camera("sim")
class SimCamera(Camera):
    """A D415-like RGB-D camera rendering the world's robot view.

    New frames come at most ``camera_hz`` times per second of sim time: a capture sooner
    than that after the last one returns the same frame (same ``capture_ns``), as a
    real camera polled faster than its frame rate would.
    """

    def __init__(self, world: SimWorld | None = None, *, noise: bool | NoiseParams = True,
                 camera_hz: float = 30.0, noise_seed: int | None = None, **world_kw: Any) -> None:
        self.world = _world(world, world_kw)
        params = noise if isinstance(noise, NoiseParams) else NoiseParams(enabled=bool(noise))
        w, h = self.world.width, self.world.height
        fx = (w / 2) / math.tan(math.radians(CAMERA_FOV_DEG) / 2)
        self._intrinsics = Intrinsics(width=w, height=h, fx=fx, fy=fx, cx=(w - 1) / 2, cy=(h - 1) / 2)
        seed = self.world.seed if noise_seed is None else noise_seed
        self.noise = SensorNoise(w, h, fx, params, seed)
        self.period_s = 1.0 / camera_hz
        self._last: CameraFrame | None = None
        self._last_t = -math.inf
        self.frames_rendered = 0

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def start(self) -> None:
        """Open the renderer on the calling (the loop's) thread, before the first tick is due."""
        self.world.warm_up()

    def capture(self) -> CameraFrame:
        """Render the world now (or return the current frame if one is less than a period old)."""
        return self._capture(deferred=False)

    def capture_deferred(self) -> CameraFrame:
        """As :meth:`capture`, with the noise model run by the first thread that reads an image.

        Rendering and the frame's random draw happen here, in capture order, so the frame is
        the one :meth:`capture` would have given for the same seed, whichever thread finishes it.
        """
        return self._capture(deferred=True)

    def _capture(self, deferred: bool) -> CameraFrame:
        t = self.world.sim_time
        if self._last is not None and t - self._last_t < self.period_s - 1e-6:
            return self._last
        # In real time the camera clock is the wall clock at render, as a real camera's mapped
        # clock would be; sim time falls behind it whenever the loop misses a tick. Faster than
        # real time, sim time (mapped to wall time at world start) is the only honest clock.
        stamp = time.time_ns() if self.world.realtime else self.world.sim_time_ns()
        rgb, z = self.world.render()
        noise, draw = self.noise, self.noise.draw()
        if deferred:
            frame = CameraFrame.deferred(lambda: noise.apply_color(rgb, draw), lambda: noise.apply_depth(z, draw),
                                         stamp, self._intrinsics)
        else:
            frame = CameraFrame(noise.apply_color(rgb, draw), noise.apply_depth(z, draw), stamp, self._intrinsics)
        self._last, self._last_t = frame, t
        self.frames_rendered += 1
        return frame

    def close(self) -> None:
        self.world.close()


@register_drive("sim")
class SimDrive(Drive):
    """A differential drive whose wheels are MuJoCo velocity servos on the world's robot."""

    def __init__(self, world: SimWorld | None = None, **world_kw: Any) -> None:
        self.world = _world(world, world_kw)

    def apply(self, linear: float, angular: float) -> None:
        self.world.set_command(linear, angular)

    def advance(self, dt: float) -> None:
        self.world.advance(dt)

    def status(self) -> DriveStatus:
        w = self.world
        v, yaw_rate = w.velocity()
        extra = {"sim_time": round(w.sim_time, 4), "stuck": w.stuck, "collision_time_s": round(w.collision_time_s, 3),
                 "last_hit": w.last_hit, "odometer_m": round(w.odometer_m, 3), "speed": round(v, 4),
                 "yaw_rate": round(yaw_rate, 4), "preset": w.preset, "seed": w.seed}
        return DriveStatus(pose=w.pose(), collisions=w.collisions, in_collision=w.in_collision, extra=extra)

    def close(self) -> None:
        self.world.set_command(0.0, 0.0)
