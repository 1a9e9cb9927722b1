"""The MCAP writer of one session: ROS 2 messages, frame-atomic zstd chunks, fsync.

A :class:`SessionWriter` is used by exactly one thread (the session's writer thread). It
writes through an unbuffered file descriptor, so a finished chunk is in the kernel as soon as
it is written and survives a ``kill -9`` of the process; :meth:`sync` adds an ``fsync`` for
power loss. Chunks are closed between framesets, never inside one, so that the chunks a
crash leaves behind hold whole frames only (see :mod:`server.recording.recover`).
"""

from __future__ import annotations

import fcntl
import json
import os
import time
from pathlib import Path
from typing import Any

from robot_agent.codec import decode_depth
from robot_agent.protocol import Command, Frameset, State
from robot_agent.safety import STEERING_LEVELS as LEVELS
from robot_agent.safety import level_key
from server.recording import ros2msgs as m

CHUNK_BYTES = 1024 * 1024
# The underlying writer must never close a chunk on its own (it would split a frameset).
_NEVER = 1 << 62
_MSG_OVERHEAD = 64  # record header, times, CDR header: enough for chunk-size accounting



def empty_histogram() -> dict[str, int]:
    return {level_key(lv): 0 for lv in LEVELS}


class BadFrame(ValueError):
    """A frameset whose images cannot be stored (undecodable depth, wrong size): skipped, counted."""


class FileSink:
    """A write-only, unbuffered, exclusively locked file that mcap's Writer can write to.

    The ``flock`` tells :meth:`RecordingManager.recover_unfinished` (in this process or
    another) that the file is live; the kernel drops it when the process dies, even by SIGKILL.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self.fd)
            raise
        self.pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self.fd, view)
            view = view[n:]
            self.pos += n
        return len(data)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        """Nothing is buffered here."""

    def fsync(self) -> None:
        os.fsync(self.fd)

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class SessionWriter:
    """Writes one session's MCAP file in the steerlab ROS 2 layout.

    Keeps the counts that end up in the catalog: frames, first/last capture time, label
    histogram, and how many frames sit in chunks that are already on disk (``durable_frames``).
    """

    def __init__(self, path: Path, session_meta: dict[str, str], chunk_bytes: int = CHUNK_BYTES) -> None:
        from server.recording.ros2writer import Ros2Writer

        self.path = Path(path)
        self.sink = FileSink(self.path)
        self.chunk_bytes = chunk_bytes
        try:
            self._w = Ros2Writer(self.sink, chunk_size=_NEVER)
        except Exception:
            self.sink.close()
            raise
        self._schemas = {name: self._w.register_msgdef(name, text) for name, text in m.MSGDEFS.items()}
        self._w.add_metadata(m.METADATA_SESSION, session_meta)
        self._pending = 0
        self._camera_written = False
        self.frames = 0
        self.durable_frames = 0
        self.messages = 0
        self.first_capture_ns: int | None = None
        self.last_capture_ns: int | None = None
        self.histogram = empty_histogram()
        self.closed = False
        self._start_event: dict[str, Any] | None = None

    @property
    def bytes(self) -> int:
        return self.sink.tell()

    @property
    def duration_s(self) -> float:
        """Capture time from the first frame written to the last, in seconds (0 before any)."""
        if self.first_capture_ns is None or self.last_capture_ns is None:
            return 0.0
        return (self.last_capture_ns - self.first_capture_ns) / 1e9

    def _put(self, topic: str, msg: dict[str, Any], ns: int, size_hint: int) -> None:
        self._w.write_message(topic, self._schemas[m.TOPICS[topic]], msg, log_time=ns, publish_time=ns)
        self._pending += size_hint + _MSG_OVERHEAD
        self.messages += 1

    def _maybe_close_chunk(self) -> None:
        if self._pending >= self.chunk_bytes:
            self.flush()

    def defer_start_event(self, event: dict[str, Any]) -> None:
        """Write ``event`` just before the first frame, stamped with its capture time (or at close)."""
        self._start_event = event

    def recorder_ns(self) -> int:
        """The stamp of an event the recorder itself notices: the last capture time written.

        Frames carry the robot's clock (sim time at ``--speed`` other than 1), so stamping such
        events with the wall clock would put them out of log-time order.
        """
        return self.last_capture_ns if self.last_capture_ns is not None else time.time_ns()

    def _write_start(self, ns: int) -> None:
        if self._start_event is not None:
            event, self._start_event = self._start_event, None
            self.write_event(event, ns)

    def write_frameset(self, fs: Frameset) -> None:
        """All messages of one capture, stamped with its capture time, in one chunk."""
        k = fs.intrinsics
        try:  # everything that can reject the frame happens before its first message is written
            depth = decode_depth(fs.depth_png)
        except ValueError as exc:  # MalformedField
            raise BadFrame(str(exc)) from None
        if depth.shape != (k.height, k.width):
            raise BadFrame(f"depth is {depth.shape[1]}x{depth.shape[0]}, intrinsics say {k.width}x{k.height}")
        raw = depth.astype("<u2", copy=False).tobytes()
        ns = fs.capture_ns
        self._write_start(ns)
        if not self._camera_written:
            self._w.add_metadata(m.METADATA_CAMERA, {key: str(v) for key, v in k.to_dict().items()})
            self._put(m.TOPIC_TF_STATIC, m.tf_static(ns), ns, 200)
            self._camera_written = True
        for topic, msg in m.frame_messages(fs, raw):
            data = msg.get("data")
            self._put(topic, msg, ns, len(data) if isinstance(data, bytes) else 300)
        self.frames += 1
        if self.first_capture_ns is None:
            self.first_capture_ns = ns
        self.last_capture_ns = ns
        self.histogram[level_key(fs.applied.angular)] += 1
        self._maybe_close_chunk()

    def write_command(self, cmd: Command) -> None:
        self._put(m.TOPIC_SENT, m.sent_twist(cmd), cmd.stamp_ns, 80)
        self._maybe_close_chunk()

    def write_state(self, st: State) -> None:
        msg = m.state_string(st)
        self._put(m.TOPIC_STATE, msg, st.stamp_ns, len(msg["data"]))
        self._maybe_close_chunk()

    def write_event(self, event: dict[str, Any], ns: int) -> None:
        msg = m.json_string(event)
        self._put(m.TOPIC_EVENTS, msg, ns, len(msg["data"]))
        self._maybe_close_chunk()

    def flush(self) -> None:
        """Close the open chunk (if any) and hand it to the kernel."""
        if self._pending:
            self._w.flush()
            self._pending = 0
        self.durable_frames = self.frames

    def sync(self) -> None:
        """:meth:`flush`, then fsync: what is written survives a power cut."""
        self.flush()
        self.sink.fsync()

    def close(self, summary: dict[str, Any] | None = None) -> None:
        """Write the summary metadata, the MCAP summary section and footer; fsync; close."""
        if self.closed:
            return
        try:
            self._write_start(time.time_ns())  # a session that never got a frame
            self.flush()
            if summary is not None:
                self._w.add_metadata(m.METADATA_SUMMARY, {k: _meta_str(v) for k, v in summary.items()})
            self._w.finish()
            self.sink.fsync()
        finally:
            self.sink.close()
            self.closed = True

    def abort(self) -> None:
        """Close the file descriptor without finishing (the file stays recoverable)."""
        self.sink.close()
        self.closed = True


def _meta_str(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, separators=(",", ":"), default=str)


def meta_strings(meta: dict[str, Any]) -> dict[str, str]:
    """MCAP metadata values must be strings: JSON-encode everything that is not."""
    return {str(k): _meta_str(v) for k, v in meta.items()}


__all__ = ["SessionWriter", "FileSink", "BadFrame", "level_key", "empty_histogram", "meta_strings", "LEVELS"]
