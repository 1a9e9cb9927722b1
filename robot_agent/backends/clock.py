"""Map a camera's frame timestamps to wall time (``time.time_ns``).

librealsense stamps each frame in one of three domains:

- ``global_time``: the device clock already translated to the host's system clock by the
  SDK (the D400 default). It is wall time in milliseconds; we use it as it is.
- ``system_time``: the host's clock when the frame reached the driver. Also wall time,
  late by the USB transfer; used as it is.
- ``hardware_clock``: the device's own clock in milliseconds since it powered up (a
  32-bit microsecond counter on D400, so it wraps every ~71.6 minutes). Its offset to
  wall time is unknown and drifts.

For the hardware clock, each frame gives one sample ``arrival_wall - hw``: the true offset
plus that frame's transport delay, which is never negative. The minimum over a sliding
window is therefore the best estimate (the least-delayed frame), robust to the jitter of
the others; the window lets drift and a changed offset take over. A backward jump of the
device clock (a wrap, a reset, a replug) or a change of domain starts a new estimate.
A ``global``/``system`` stamp more than ``max_skew`` away from the arrival time is not
trusted either: the mapper then falls back to the same estimate as for the hardware clock.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

MS = 1_000_000  # ns per ms


@dataclass
class ClockMapper:
    """Stateful per-stream mapper; feed it every frame in arrival order."""

    window_ns: int = 10_000 * MS
    max_skew_ns: int = 2_000 * MS
    resets: int = 0
    _domain: str | None = None
    _last_hw_ns: int | None = None
    # Monotonic deque of (arrival_ns, sample) with increasing samples: the front is the minimum.
    _samples: collections.deque[tuple[int, int]] = field(default_factory=collections.deque)

    @property
    def offset_ns(self) -> int | None:
        """The current offset estimate (wall = device + offset), or None before any sample."""
        return self._samples[0][1] if self._samples else None

    def to_wall_ns(self, timestamp_ms: float, domain: str, arrival_ns: int) -> int:
        """Wall-clock capture time of a frame stamped ``timestamp_ms`` in ``domain``.

        ``domain`` is a librealsense ``timestamp_domain`` name (``"global_time"``,
        ``"system_time"``, ``"hardware_clock"``); ``arrival_ns`` is ``time.time_ns()``
        when the frame reached us.
        """
        stamp_ns = int(round(timestamp_ms * MS))
        if domain in ("global_time", "system_time") and abs(arrival_ns - stamp_ns) <= self.max_skew_ns:
            self._domain = domain
            return stamp_ns
        if domain != self._domain or (self._last_hw_ns is not None and stamp_ns < self._last_hw_ns - MS):
            self._restart()
        self._domain = domain
        self._last_hw_ns = stamp_ns
        sample = arrival_ns - stamp_ns
        while self._samples and self._samples[-1][1] >= sample:
            self._samples.pop()
        self._samples.append((arrival_ns, sample))
        while self._samples[0][0] < arrival_ns - self.window_ns and len(self._samples) > 1:
            self._samples.popleft()
        return stamp_ns + self._samples[0][1]

    def _restart(self) -> None:
        if self._domain is not None:
            self.resets += 1
        self._samples.clear()
        self._last_hw_ns = None
