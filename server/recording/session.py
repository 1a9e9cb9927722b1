"""One live recording: a bounded queue, a writer thread, and the loss accounting.

Producers (Zenoh callback threads) only ever call ``put_nowait`` on the queue, so they never
block. A frameset that does not fit is counted as ``lost_overflow``; a jump in frameset
sequence numbers is counted as ``lost_gap``. Both become ``/steerlab/events`` messages,
written by the writer thread (the queue may be full exactly when an overflow happens, so
events travel through a small side list instead of the queue).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from robot_agent.protocol import Command, Frameset, State
from server.recording.writer import BadFrame, SessionWriter

log = logging.getLogger(__name__)

_STOP = object()


@dataclass
class Counters:
    """Loss and progress counts of a session, shared between producers and the writer."""

    received: int = 0
    lost_gap: int = 0
    lost_overflow: int = 0
    lost_bad: int = 0
    dropped_other: int = 0
    seq_resets: int = 0
    duplicates: int = 0
    last_seq: int | None = None
    overflow_pending: int = 0
    overflow_from: int | None = None
    overflow_to: int | None = None
    events: list[tuple[dict[str, Any], int]] = field(default_factory=list)


class ActiveSession:
    """A session being recorded. Created by :class:`RecordingManager`, which owns its lifecycle."""

    def __init__(
        self,
        session_id: str,
        robot_id: str,
        writer: SessionWriter,
        queue_size: int,
        sync_interval_s: float,
        on_progress: Callable[["ActiveSession"], None] | None = None,
    ) -> None:
        self.session_id = session_id
        self.robot_id = robot_id
        self.writer = writer
        self.queue: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self.sync_interval_s = sync_interval_s
        self.on_progress = on_progress
        self.counters = Counters()
        self.lock = threading.Lock()
        self.started_mono = time.monotonic()
        self.error: str | None = None
        self.accepting = True
        self._pending_events: list[tuple[dict[str, Any], int]] = []
        self.thread = threading.Thread(target=self._run, name=f"recorder-{session_id}", daemon=True)

    def start(self) -> None:
        # stamped with the first frame's capture time, so the file stays in log-time order
        self.writer.defer_start_event({"type": "start", "session_id": self.session_id, "robot_id": self.robot_id})
        self.thread.start()

    # -- producers (any thread, never block) ------------------------------------------------

    def offer_frameset(self, fs: Frameset, received_ns: int) -> None:
        c = self.counters
        with self.lock:
            if not self.accepting:
                if self.error is not None:
                    c.lost_overflow += 1  # the writer died: nothing is written, all of it is lost
                return
            c.received += 1
            last = c.last_seq
            if last is not None:
                if fs.seq == last:
                    c.duplicates += 1
                    return
                if fs.seq < last:
                    c.seq_resets += 1
                    c.events.append(({"type": "seq_reset", "from_seq": last, "to_seq": fs.seq}, fs.capture_ns))
                elif fs.seq > last + 1:
                    lost = fs.seq - last - 1
                    c.lost_gap += lost
                    c.events.append(
                        ({"type": "gap", "from_seq": last + 1, "to_seq": fs.seq - 1, "lost": lost}, fs.capture_ns)
                    )
            c.last_seq = fs.seq
            try:
                self.queue.put_nowait(("frame", fs, received_ns))
            except queue.Full:
                c.lost_overflow += 1
                c.overflow_pending += 1
                c.overflow_from = fs.seq if c.overflow_from is None else c.overflow_from
                c.overflow_to = fs.seq

    def offer(self, kind: str, obj: Command | State) -> None:
        """Queue a sent command or a state; when the queue is full it is counted in ``dropped_other``."""
        with self.lock:
            if not self.accepting:
                return
            try:
                self.queue.put_nowait((kind, obj, 0))
            except queue.Full:
                self.counters.dropped_other += 1

    # -- writer thread ----------------------------------------------------------------------

    def _drain_events(self, upto_ns: int | None = None) -> None:
        """Write the events noticed so far whose stamp is at most ``upto_ns`` (all if None).

        A gap event is stamped with the capture time of the frame after the gap and noticed when
        that frame arrives, while earlier frames may still be queued: it waits here until the
        writer reaches that frame, so the file stays in log-time order.
        """
        c = self.counters
        with self.lock:
            events, c.events = c.events, []
            if c.overflow_pending:
                events.append(
                    (
                        {"type": "overflow", "from_seq": c.overflow_from, "to_seq": c.overflow_to,
                         "lost": c.overflow_pending, "dropped_other": c.dropped_other},
                        self.writer.recorder_ns(),
                    )
                )
                c.overflow_pending, c.overflow_from, c.overflow_to = 0, None, None
        pending = sorted(self._pending_events + events, key=lambda e: e[1])
        ready = [e for e in pending if upto_ns is None or e[1] <= upto_ns]
        self._pending_events = pending[len(ready):] if upto_ns is not None else []
        for event, ns in ready:
            self.writer.write_event(event, ns)

    def _handle(self, item: tuple[str, Any, int]) -> None:
        kind, obj, _ = item
        if kind == "frame":
            try:
                self.writer.write_frameset(obj)
            except BadFrame as exc:
                with self.lock:
                    self.counters.lost_bad += 1
                log.warning("session %s: frame %d not stored: %s", self.session_id, obj.seq, exc)
                self.writer.write_event({"type": "bad_frame", "seq": obj.seq, "error": str(exc)}, obj.capture_ns)
        elif kind == "cmd":
            self.writer.write_command(obj)
        elif kind == "state":
            self.writer.write_state(obj)

    def _run(self) -> None:
        next_sync = time.monotonic() + self.sync_interval_s
        item = None
        try:
            while True:
                item = None
                try:
                    item = self.queue.get(timeout=max(0.0, next_sync - time.monotonic()))
                except queue.Empty:
                    item = None
                if item is _STOP:
                    break
                frame = item[1] if isinstance(item, tuple) and item[0] == "frame" else None
                last = self.writer.last_capture_ns
                self._drain_events(frame.capture_ns if frame is not None else -1 if last is None else last)
                if item is not None:
                    self._handle(item)
                if time.monotonic() >= next_sync:
                    self.writer.sync()
                    next_sync = time.monotonic() + self.sync_interval_s
                    if self.on_progress:
                        self.on_progress(self)
        except Exception as exc:  # disk full, a bad frame...: the session fails, loudly
            log.exception("recorder of session %s failed", self.session_id)
            self.error = f"{type(exc).__name__}: {exc}"
            with self.lock:
                self.accepting = False
                if isinstance(item, tuple) and item[0] == "frame":
                    self.counters.lost_overflow += 1  # the frame it failed on
            self._discard_queue()

    def _discard_queue(self) -> None:
        """After a writer failure: what is still queued counts as lost, not silently dropped."""
        while True:
            try:
                item = self.queue.get_nowait()
            except queue.Empty:
                return
            if item is _STOP:
                return
            with self.lock:
                if item[0] == "frame":
                    self.counters.lost_overflow += 1
                else:
                    self.counters.dropped_other += 1

    def finish(self, timeout_s: float = 30.0) -> None:
        """Stop accepting, let the writer drain the queue, and join it."""
        with self.lock:
            self.accepting = False
        if self.thread.is_alive():
            deadline = time.monotonic() + timeout_s
            while self.thread.is_alive():
                try:
                    self.queue.put(_STOP, timeout=0.1)
                    break
                except queue.Full:
                    if time.monotonic() > deadline:
                        break
            self.thread.join(max(0.0, deadline - time.monotonic()))
        if self.thread.is_alive():
            self.error = self.error or "writer thread did not finish in time"
        elif self.error is None:
            self._drain_events()

    def elapsed_s(self) -> float:
        return time.monotonic() - self.started_mono

    def status(self) -> dict[str, Any]:
        c, w = self.counters, self.writer
        return {
            "session_id": self.session_id,
            "robot_id": self.robot_id,
            "elapsed_s": round(self.elapsed_s(), 3),
            "frames": w.frames,
            "durable_frames": w.durable_frames,
            "received": c.received,
            "queued": self.queue.qsize(),
            "bytes": w.bytes,
            "duration_s": w.duration_s,
            "lost_gap": c.lost_gap,
            "lost_overflow": c.lost_overflow,
            "lost_bad": c.lost_bad,
            "dropped_other": c.dropped_other,
            "seq_resets": c.seq_resets,
            "path": str(w.path),
            "error": self.error,
        }
