"""Traffic statistics per Zenoh key expression: the data behind the System page.

Every message the server receives or sends is counted here by key: message and byte totals,
a sliding-window rate and bandwidth, frame sequence gaps (drops) and decode errors. The
result is a small graph, agents and the server as nodes and key expressions as edges, like
the ROS graph of the paper's Fig. 2.

Counting happens on Zenoh's callback threads and on the event loop, so the counters sit
behind one lock; each update is a few arithmetic operations.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

SERVER_NODE = "server"
WINDOW_S = 2.0


@dataclass
class KeyStats:
    """Counters of one key expression in one direction."""

    key: str
    source: str
    target: str
    kind: str
    messages: int = 0
    bytes: int = 0
    drops: int = 0
    decode_errors: int = 0
    last_seq: int | None = None
    last_at: float | None = None
    first_at: float | None = None
    window: deque[tuple[float, int]] = field(default_factory=deque)

    def add(self, now: float, size: int, seq: int | None) -> None:
        self.messages += 1
        self.bytes += size
        self.last_at = now
        if self.first_at is None:
            self.first_at = now
        self.window.append((now, size))
        if seq is not None:
            if self.last_seq is not None and seq > self.last_seq + 1:
                self.drops += seq - self.last_seq - 1
            self.last_seq = seq
        self._prune(now)

    def _prune(self, now: float) -> None:
        while self.window and self.window[0][0] < now - WINDOW_S:
            self.window.popleft()

    def snapshot(self, now: float) -> dict[str, Any]:
        self._prune(now)
        n = len(self.window)
        # A stream younger than the window is averaged over its actual life.
        span = WINDOW_S if self.first_at is None else min(WINDOW_S, max(now - self.first_at, 0.05))
        rate = n / span
        bw = sum(s for _, s in self.window) / span
        return {
            "key": self.key,
            "source": self.source,
            "target": self.target,
            "kind": self.kind,
            "messages": self.messages,
            "bytes": self.bytes,
            "rate_hz": round(rate, 2),
            "bandwidth_bps": round(bw * 8, 1),
            "drops": self.drops,
            "decode_errors": self.decode_errors,
            "last_seq": self.last_seq,
            "age_s": None if self.last_at is None else round(now - self.last_at, 3),
        }


class Topology:
    """Thread-safe traffic counters for every (key, direction) seen by the server."""

    def __init__(self, clock: Any = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._keys: dict[tuple[str, str], KeyStats] = {}
        self.unattributed_errors = 0

    def _get(self, key: str, source: str, target: str, kind: str) -> KeyStats:
        k = (key, source)
        st = self._keys.get(k)
        if st is None:
            st = self._keys[k] = KeyStats(key, source, target, kind)
        return st

    def received(self, key: str, robot_id: str, kind: str, size: int, seq: int | None = None) -> None:
        """Count a message from agent ``robot_id`` to the server."""
        with self._lock:
            self._get(key, robot_id, SERVER_NODE, kind).add(self._clock(), size, seq)

    def sent(self, key: str, robot_id: str, kind: str, size: int) -> None:
        """Count a message from the server to agent ``robot_id``."""
        with self._lock:
            self._get(key, SERVER_NODE, robot_id, kind).add(self._clock(), size, None)

    def decode_error(self, key: str, robot_id: str | None, kind: str) -> None:
        """Count a payload on ``key`` that failed to decode."""
        with self._lock:
            if robot_id is None:
                self.unattributed_errors += 1
                return
            self._get(key, robot_id, SERVER_NODE, kind).decode_errors += 1

    def edges(self) -> list[dict[str, Any]]:
        """A snapshot of every key's counters, sorted by key."""
        now = self._clock()
        with self._lock:
            return sorted((s.snapshot(now) for s in self._keys.values()), key=lambda e: (e["key"], e["source"]))

    def drops(self, key: str, source: str) -> int:
        """Frame sequence gaps counted so far on ``key`` from ``source``."""
        with self._lock:
            st = self._keys.get((key, source))
            return st.drops if st else 0
