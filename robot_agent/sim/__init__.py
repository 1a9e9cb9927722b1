"""The MuJoCo simulator that stands in for the robot, and an expert driver for it.

Importing this package is cheap: MuJoCo is imported only when a world is built, so an
agent on a real robot never loads it. Use :func:`build_sim` to get a camera and a drive
sharing one world::

    camera, drive, world = build_sim("office", seed=3)
    drive.apply(0.1, 0.0); drive.advance(1 / 30); frame = camera.capture()

See ``docs/simulator.md`` for the robot, camera and noise models and the presets.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from robot_agent.sim.backend import SimCamera, SimDrive
    from robot_agent.sim.world import SimWorld

WORLD_PRESETS: list[str] = ["empty_room", "office", "corridor", "warehouse", "apartment", "crowd", "dark_hall"]
"""Names accepted by :func:`build_sim` (kept equal to ``presets.PRESETS`` by a test)."""


def build_sim(preset: str = "office", seed: int = 0, *, realtime: bool = True, noise: bool = True,
              camera_hz: float = 30.0, **kw: Any) -> tuple["SimCamera", "SimDrive", "SimWorld"]:
    """Build a world and the ``sim`` camera and drive on it.

    ``realtime`` is a hint for the agent loop (it decides whether to sleep; the sim only
    steps when told). ``noise=False`` gives ideal depth and color. Extra keywords go to
    :class:`SimWorld` (``width``, ``height``, ``start_wall_ns``); ``noise_seed`` goes to
    the camera.
    """
    if preset not in WORLD_PRESETS:
        raise ValueError(f"unknown world preset {preset!r}; known: {WORLD_PRESETS}")
    from robot_agent.sim.backend import SimCamera, SimDrive
    from robot_agent.sim.world import SimWorld

    noise_seed = kw.pop("noise_seed", None)
    world = SimWorld(preset, seed, realtime=realtime, **kw)
    camera = SimCamera(world, noise=noise, camera_hz=camera_hz, noise_seed=noise_seed)
    return camera, SimDrive(world), world


__all__ = ["WORLD_PRESETS", "build_sim"]
