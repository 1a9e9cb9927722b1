"""The line protocol between the agent and the Arduino motor controller, and wheel kinematics.

Every message is one ASCII line ending in ``\\n``, at most 64 bytes, fields separated by
single spaces, numbers as decimal integers. ``seq`` is chosen by the host (1..2^31-1)
and echoed in the reply, so the host can match replies and measure round trips.

Host to controller::

    P <seq>                                        ping          -> A <seq> steerlab <version>
    C <steps_per_m> <max_steps_s> <accel_steps_s2> <watchdog_ms> <seq>
                                                   configure     -> A <seq>
    V <left_mm_s> <right_mm_s> <seq>               wheel speeds  -> A <seq> <l_steps_s> <r_steps_s> <l_pos> <r_pos>
    H <seq>                                        heartbeat     -> A <seq>
    S <seq>                                        stop now      -> A <seq> 0 0 <l_pos> <r_pos>

Controller to host, unsolicited::

    R steerlab <version>     booted (after a reset: configuration is lost, send C again)
    W TIMEOUT                the watchdog stopped the motors: no V or H for watchdog_ms

Errors: ``E <seq> <code>``, code one of PARSE, UNKNOWN, RANGE, UNCONFIGURED, OVERFLOW
(``seq`` is 0 when the line was too garbled to read one).

The watchdog lives on the controller, so it also stops the robot when the Jetson hangs,
the USB cable falls out or the agent crashes: motors stop when no V or H arrived for
``watchdog_ms`` (default 300) while they turn, and V is refused with UNCONFIGURED until
C arrived.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

PROTOCOL_VERSION = 1
MAX_LINE = 64


def wheel_speeds(linear: float, angular: float, wheel_base_m: float) -> tuple[float, float]:
    """Left and right wheel ground speeds (m/s) of a differential drive; angular > 0 turns left."""
    half = angular * wheel_base_m / 2.0
    return linear - half, linear + half


def steps_per_metre(wheel_radius_m: float, steps_per_rev: int, microsteps: int = 1) -> float:
    """Stepper (micro)steps for one metre of travel of a wheel of radius ``wheel_radius_m``."""
    if wheel_radius_m <= 0 or steps_per_rev <= 0 or microsteps <= 0:
        raise ValueError("radius, steps per revolution and microsteps must be positive")
    return steps_per_rev * microsteps / (2.0 * math.pi * wheel_radius_m)


@dataclass(frozen=True)
class Reply:
    """One parsed line from the controller. ``kind`` is A, E, W or R."""

    kind: str
    seq: int
    fields: tuple[str, ...]


class LineError(ValueError):
    """A line from the controller that does not parse."""


def parse_reply(line: bytes) -> Reply:
    """Parse one line (without or with its newline) sent by the controller."""
    try:
        text = line.decode("ascii").strip()
    except UnicodeDecodeError:
        raise LineError(f"non-ASCII line {line!r}") from None
    parts = text.split()
    if not parts or len(text) > MAX_LINE:
        raise LineError(f"empty or oversized line {line!r}")
    kind = parts[0]
    if kind in ("A", "E"):
        if len(parts) < 2 or not parts[1].isdigit():
            raise LineError(f"{kind} line without a sequence number: {text!r}")
        return Reply(kind, int(parts[1]), tuple(parts[2:]))
    if kind in ("W", "R"):
        return Reply(kind, 0, tuple(parts[1:]))
    raise LineError(f"unknown reply {text!r}")


def fmt(*fields: object) -> bytes:
    """One host line from its fields."""
    line = " ".join(str(f) for f in fields).encode("ascii") + b"\n"
    if len(line) > MAX_LINE:
        raise ValueError(f"line of {len(line)} bytes exceeds {MAX_LINE}")
    return line


@dataclass
class Odometry:
    """Dead reckoning from the controller's step counters (open-loop steppers: commanded = done)."""

    steps_per_m: float
    wheel_base_m: float
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    _last: tuple[int, int] | None = None

    def reset_counters(self) -> None:
        """The controller rebooted and its counters restarted at zero; keep the pose."""
        self._last = None

    def update(self, left_pos: int, right_pos: int) -> None:
        if self._last is not None:
            dl = _wrap32(left_pos - self._last[0]) / self.steps_per_m
            dr = _wrap32(right_pos - self._last[1]) / self.steps_per_m
            ds, dyaw = (dl + dr) / 2.0, (dr - dl) / self.wheel_base_m
            mid = self.yaw + dyaw / 2.0
            self.x += ds * math.cos(mid)
            self.y += ds * math.sin(mid)
            self.yaw = math.atan2(math.sin(self.yaw + dyaw), math.cos(self.yaw + dyaw))
        self._last = (left_pos, right_pos)

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.yaw)


def _wrap32(d: int) -> int:
    """A difference of two int32 counters, correct across wrap-around."""
    return (d + 2**31) % 2**32 - 2**31
