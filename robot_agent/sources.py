"""Local command sources: what proposes commands on the robot itself.

The sim expert (for unattended collection) is the agent's *source*: it is asked for a command
each tick, but only while no operator command is live, so any operator command takes over at
once. The autopilot (a trained model) has a slot of its own: it is asked every tick, and its
newest output steers only while the operator's commands ask for autopilot mode (see
``robot_agent/agent.py``).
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

    def _time(self, now_ns: int) -> float:
        """Sim seconds where the world has them (the expert's delay is in sim time), else since start."""
        world = getattr(self.expert, "world", None)
        if world is not None and hasattr(world, "sim_time"):
            return float(world.sim_time)
        if self._t0_ns is None:
            self._t0_ns = now_ns
        return (now_ns - self._t0_ns) / 1e9

    def propose(self, frame: CameraFrame, now_ns: int) -> tuple[float, float, Mode]:
        """Steer by the expert, as its operator would: with its reaction delay and noise."""
        return LINEAR_SPEED, float(self.expert.decide(self._time(now_ns))), Mode.TELEOP

    def label(self, now_ns: int) -> float:
        """The expert's ideal action for the world as it is now (no delay, no noise): the
        frame's expert label, recorded whoever drives (automated DAgger labels with it)."""
        return float(self.expert.observe(self._time(now_ns)))
