"""Where a camera tick's time goes, kept for the ticks that made the loop miss one.

The loop counts a missed tick when a tick ends more than a whole period after the next one was
due. To say why, each tick is split into phases: ``wake`` (how late the tick started against
its schedule: the sleep overshooting, or lateness carried over from the tick before), then
``capture`` (the camera; in the sim, rendering), ``encode`` (JPEG and PNG, when the loop encodes
inline), ``publish`` (Zenoh's ``put``, or handing the frame to the encoder threads), ``decide``
(autopilot, local source, the command gate), ``state`` (the State message, at ``state_hz``) and
``step`` (the drive's step: a physics step in the sim, nothing on most hardware). The phases of
every tick that made the loop miss are kept (the newest ``keep``, each with its tick's number
since the last reset, from 1, and its ``time.perf_counter`` at the end, ``at_s``), with the
longest time each phase has taken.

Where Linux gives a thread its scheduler statistics (``/proc/thread-self/schedstat``: CPU time
run and time spent runnable but waiting for a core), each miss also says how the tick's wall
time splits into CPU the loop ran (``cpu_ms``), waiting for a core (``runqueue_ms``, and
``wake_runqueue_ms`` for its wake-up) and the rest, blocked (``blocked_ms``: Python's interpreter
lock held by another thread, a lock, I/O). That tells slow code from a starved thread. It costs
eight clock reads and two 1 µs reads of that file a tick.
"""

from __future__ import annotations

import os
import threading
import time
from collections import Counter, deque
from typing import Any

PHASES = ("wake", "capture", "encode", "publish", "decide", "state", "step")


class TickTiming:
    """Per-tick phase times of the agent's loop; the misses' breakdown and each phase's maximum."""

    def __init__(self, keep: int = 64) -> None:
        self._keep = keep
        self._lock = threading.Lock()
        self._cur: dict[str, float] = {}
        self._t = 0.0
        self._fd: int | None = None  # the loop thread's schedstat, opened by it on its first tick
        self._sched_ok = True
        self._begin_stat: tuple[int, int] | None = None
        self._end_delay: int | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the misses and maxima so far (a benchmark calls it at its window's start)."""
        with self._lock:
            self._missed: deque[dict[str, float]] = deque(maxlen=self._keep)
            self._max_ms = dict.fromkeys(PHASES, 0.0)
            self._ticks = 0

    def _schedstat(self) -> tuple[int, int] | None:
        """(CPU ns run, ns waited runnable) of the calling thread, or None where Linux has none."""
        if not self._sched_ok:
            return None
        try:
            if self._fd is None:
                self._fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
            run, delay, _ = os.pread(self._fd, 128, 0).split()
            return int(run), int(delay)
        except (OSError, ValueError):
            self._sched_ok = False
            return None

    def begin(self, scheduled: float) -> None:
        """A tick starts now; ``scheduled`` is when it was due (``time.perf_counter`` seconds)."""
        now = time.perf_counter()
        self._cur = {"wake": max(0.0, now - scheduled) * 1e3}
        self._begin_stat = self._schedstat()
        self._t = time.perf_counter()

    def mark(self, phase: str) -> None:
        """The phase ``phase`` ended now: add the time since the last mark to it."""
        now = time.perf_counter()
        self._cur[phase] = self._cur.get(phase, 0.0) + (now - self._t) * 1e3
        self._t = now

    def end(self, missed: int, late_ms: float) -> None:
        """The tick is over; ``missed`` ticks were skipped after it, the loop ``late_ms`` behind."""
        cur = self._cur
        stat, begun, end_delay = self._schedstat(), self._begin_stat, self._end_delay
        self._end_delay = stat[1] if stat is not None else None
        with self._lock:
            self._ticks += 1
            for phase, ms in cur.items():
                if ms > self._max_ms.get(phase, 0.0):
                    self._max_ms[phase] = ms
            if missed:
                record: dict[str, float] = {"tick": self._ticks, "at_s": round(time.perf_counter(), 4), "missed": missed,
                                            "late_ms": round(late_ms, 3)}
                record.update((p, round(cur.get(p, 0.0), 3)) for p in PHASES)
                if stat is not None and begun is not None:
                    wall = sum(cur.get(p, 0.0) for p in PHASES if p != "wake")
                    record["cpu_ms"] = round((stat[0] - begun[0]) / 1e6, 3)
                    record["runqueue_ms"] = round((stat[1] - begun[1]) / 1e6, 3)
                    record["blocked_ms"] = round(max(0.0, wall - record["cpu_ms"] - record["runqueue_ms"]), 3)
                    if end_delay is not None:
                        record["wake_runqueue_ms"] = round((begun[1] - end_delay) / 1e6, 3)
                self._missed.append(record)

    def close(self) -> None:
        """Close the schedstat file (the loop calls it as it ends)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def summary(self) -> dict[str, Any]:
        """The misses kept (each with its phases), which phase was longest in each, and maxima."""
        with self._lock:
            missed = list(self._missed)
            max_ms = {p: round(v, 3) for p, v in self._max_ms.items()}
            ticks = self._ticks
        longest = Counter(max(PHASES, key=lambda p: m[p]) for m in missed)
        return {"ticks": ticks, "misses": missed, "longest_phase": dict(longest), "max_ms": max_ms}
