"""Local command sources: who drives when no operator does.

The sim expert (for unattended collection) is one; the autopilot (a trained model) is
another. The agent asks its source for a command each tick, but only while no operator
command is live, so any operator command takes over at once.
"""

from __future__ import annotations

from typing import Any

from robot_agent.hardware.base import CameraFrame
from robot_agent.protocol import Mode
from robot_agent.safety import LINEAR_SPEED


class ExpertSource:
    """Adapts the sim's privileged-geometry expert driver to the agent's CommandSource."""

    name = "expert"

    def __init__(self, expert: Any, t0_ns: int | None = None) -> None:
        self.expert = expert
        self._t0_ns = t0_ns

    def propose(self, frame: CameraFrame, now_ns: int) -> tuple[float, float, Mode]:
        """Steer by the expert. Its reaction delay is in sim seconds, so it gets sim time."""
        world = getattr(self.expert, "world", None)
        if world is not None and hasattr(world, "sim_time"):
            t = float(world.sim_time)
        else:
            if self._t0_ns is None:
                self._t0_ns = now_ns
            t = (now_ns - self._t0_ns) / 1e9
        return LINEAR_SPEED, float(self.expert.decide(t)), Mode.TELEOP
