"""Safety on the robot: quantization, limits, stale-command rejection and the watchdog.

The agent never trusts the sender. Whatever arrives is quantized to the steering levels and
clamped; stale, duplicated or out-of-order commands are ignored; and when no valid command has
come for ``cmd_timeout`` the robot stops and says why. Zenoh's own lease takes seconds to notice
a frozen peer, so this is the first line of defence, not the transport.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from robot_agent.protocol import AppliedCommand, Command, Mode

ANGULAR_LIMIT = 0.3
ANGULAR_STEP = 0.1
LINEAR_SPEED = 0.1
MAX_LEVEL = 3
STEERING_LEVELS: tuple[float, ...] = tuple(round(i * ANGULAR_STEP, 1) for i in range(-MAX_LEVEL, MAX_LEVEL + 1))
"""The steering levels, rad/s (the paper's -0.3..0.3 in 0.1 steps): the one definition, used by the
agent, the sim's expert, the recorder, curation, datasets and learning."""


def level_key(angular: float) -> str:
    """The histogram key of an angular velocity: its nearest steering level as "-0.3".."0.3"."""
    nearest = min(STEERING_LEVELS, key=lambda lv: abs(lv - angular))
    return f"{nearest + 0.0:.1f}"


def quantize_angular(value: float) -> float:
    """Nearest steering level in -0.3..0.3 rad/s (0.1 steps); NaN gives 0."""
    if math.isnan(value):
        return 0.0
    value = max(-ANGULAR_LIMIT, min(ANGULAR_LIMIT, value))
    level = round(value / ANGULAR_STEP)
    return round(level * ANGULAR_STEP, 1)


def quantize_linear(value: float) -> float:
    """0.1 m/s forward if at least half of that is asked for, else 0. Never reverse."""
    return LINEAR_SPEED if math.isfinite(value) and value >= LINEAR_SPEED / 2 else 0.0


def level_of(angular: float) -> int:
    """The steering level index -3..3 of a quantized angular velocity."""
    return int(round(quantize_angular(angular) / ANGULAR_STEP))


STOP_REASONS = ("no_command", "cmd_timeout", "stop_command", "no_model", "shutdown")


@dataclass
class Decision:
    """What the gate lets the drive do now, and why it stops if it does."""

    applied: AppliedCommand
    stop_reason: str | None


@dataclass
class _SenderTrack:
    seq: int
    stamp_ns: int


class CommandGate:
    """Filters incoming commands and runs the command watchdog.

    ``offer`` is called for each decoded command with the agent's clock at receipt; ``decide``
    is called once per tick and returns the command to apply. A command is rejected when its
    sequence number does not increase for its sender (duplicate or out of order), or, when
    ``max_age_s`` is set, when it was sent longer ago than that (needs synchronized clocks, so
    it can be disabled for robots without NTP). A sender that restarts (sequence numbers going
    back to small values after a silence longer than ``cmd_timeout``) is accepted again.
    """

    def __init__(self, cmd_timeout_s: float = 0.3, max_age_s: float | None = 1.0) -> None:
        if cmd_timeout_s <= 0:
            raise ValueError("cmd_timeout must be positive")
        self.cmd_timeout_ns = int(cmd_timeout_s * 1e9)
        self.max_age_ns = None if max_age_s is None else int(max_age_s * 1e9)
        self._senders: dict[str, _SenderTrack] = {}
        self._latest: Command | None = None
        self._latest_rx_ns = 0
        self.accepted = 0
        self.rejected_stale = 0
        self.rejected_order = 0

    @property
    def rejected(self) -> int:
        return self.rejected_stale + self.rejected_order

    @property
    def latest(self) -> Command | None:
        return self._latest

    def offer(self, cmd: Command, now_ns: int) -> bool:
        """Consider a decoded command received at ``now_ns``; return whether it was accepted."""
        if self.max_age_ns is not None and now_ns - cmd.stamp_ns > self.max_age_ns:
            self.rejected_stale += 1
            return False
        track = self._senders.get(cmd.sender)
        if track is not None and cmd.seq <= track.seq:
            restarted = cmd.stamp_ns - track.stamp_ns > self.cmd_timeout_ns
            if not restarted:
                self.rejected_order += 1
                return False
        self._senders[cmd.sender] = _SenderTrack(cmd.seq, cmd.stamp_ns)
        self._latest = cmd
        self._latest_rx_ns = now_ns
        self.accepted += 1
        return True

    def decide(self, now_ns: int) -> Decision:
        """The quantized command to apply at ``now_ns``, or a stop with its reason."""
        cmd = self._latest
        if cmd is None:
            return Decision(AppliedCommand(0, 0.0, 0.0, Mode.STOP), "no_command")
        if now_ns - self._latest_rx_ns > self.cmd_timeout_ns:
            return Decision(AppliedCommand(cmd.seq, 0.0, 0.0, Mode.STOP), "cmd_timeout")
        if cmd.mode == Mode.STOP:
            return Decision(AppliedCommand(cmd.seq, 0.0, 0.0, Mode.STOP), "stop_command")
        linear = quantize_linear(cmd.linear)
        angular = quantize_angular(cmd.angular)
        return Decision(AppliedCommand(cmd.seq, linear, angular, cmd.mode), None)
