"""A frame index of a recording, cached under ``<data>/cache/``, and a random-access frame reader.

Building the index walks the MCAP once: every chunk is decompressed and, for each frame (the
messages sharing one capture time), it notes in which chunk and at which offset its color and
depth messages are, and its label from ``/steerlab/frame``. It also gathers the series the
viewer draws under the timeline: commands sent, states (collisions, watchdog stops), events.
The index is saved to ``<data>/cache/<recording>.frames.npz``, keyed by the recording's size and
mtime, so it is rebuilt only if the file changes; the recording itself is only ever opened
read-only.

:class:`FrameReader` then fetches frame ``i`` with one ``pread`` of its chunk and one zstd
decompression (a ~1 MiB chunk holds several frames, and the last few chunks are kept), so a
scrub costs a few milliseconds a frame.
"""

from __future__ import annotations

import json
import math
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from server.curate import mcapio
from server.recording.ros2msgs import (  # the recorder owns the MCAP layout
    TOPIC_APPLIED,
    TOPIC_COLOR,
    TOPIC_DEPTH,
    TOPIC_DEPTH_LEGACY,
    TOPIC_EVENTS,
    TOPIC_FRAME,
    TOPIC_DEPTH_INFO,
    TOPIC_INFO,
    TOPIC_SENT,
    TOPIC_STATE,
)

INDEX_VERSION = 4
PER_FRAME_TOPICS = (TOPIC_COLOR, TOPIC_DEPTH, TOPIC_DEPTH_LEGACY, TOPIC_INFO, TOPIC_DEPTH_INFO, TOPIC_FRAME, TOPIC_APPLIED)
MODES = ("stop", "teleop", "autopilot")


class RecordingError(RuntimeError):
    """A session's recording cannot be used; the message names the file and the reason."""


class RecordingMissing(RecordingError, FileNotFoundError):
    """The session's MCAP file is not where the catalog says."""


class RecordingCorrupt(RecordingError):
    """The file is not a readable MCAP, or a chunk of it is damaged."""


class MissingTopics(RecordingError):
    """The MCAP lacks topics a steerlab session needs."""


_ARRAYS = (
    "seq", "capture_ns", "cmd_seq", "linear", "angular", "mode",
    "color_chunk", "color_off", "color_len", "depth_chunk", "depth_off", "depth_len",
    "chunk_offset", "chunk_length", "chunk_usize", "chunk_comp", "chunk_crc",
    "sent_ns", "sent_linear", "sent_angular",
    "state_ns", "state_collisions", "state_in_collision", "state_watchdog_ok",
    "expert_angular",
)  # fmt: skip


@dataclass
class FrameIndex:
    """Where every frame of one recording is, and the series drawn under its timeline."""

    arrays: dict[str, np.ndarray]
    width: int
    height: int
    depth_encoding: str
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    topics: dict[str, dict[str, Any]] = field(default_factory=dict)
    state_stop: list[str | None] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    truncated: bool = False
    incomplete_frames: int = 0
    key: str = ""

    def __getattr__(self, name: str) -> np.ndarray:
        arrays: dict[str, np.ndarray] | None = self.__dict__.get("arrays")
        if arrays is not None and name in arrays:
            return arrays[name]
        raise AttributeError(name)

    @property
    def n(self) -> int:
        return len(self.arrays["seq"])

    def save(self, path: Path) -> None:
        """Write the index atomically (a reader never sees half a cache file)."""
        extra = {k: getattr(self, k) for k in ("width", "height", "depth_encoding", "metadata", "topics",
                                               "state_stop", "events", "truncated", "incomplete_frames", "key")}
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".{os.getpid()}.{threading.get_ident()}.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, allow_pickle=False, extra=np.frombuffer(json.dumps(extra).encode(), np.uint8), **self.arrays)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path) -> FrameIndex:
        with np.load(path) as z:
            arrays = {k: z[k] for k in _ARRAYS}
            extra = json.loads(z["extra"].tobytes().decode())
        return cls(arrays=arrays, **extra)


def _file_key(path: Path) -> str:
    st = path.stat()
    return f"v{INDEX_VERSION}:{st.st_size}:{st.st_mtime_ns}"


def _decoder(schema: Any, encoding: str) -> Any:
    from mcap_ros2.decoder import DecoderFactory

    dec = DecoderFactory().decoder_for(encoding, schema)
    if dec is None:
        raise RecordingCorrupt(f"cannot decode {schema.name!r} messages encoded as {encoding!r}")
    return dec


def build_index(path: Path) -> FrameIndex:
    """Walk the recording once and index its frames (see the module docstring)."""
    path = Path(path)
    if not path.exists():
        raise RecordingMissing(f"recording {path} does not exist")
    key = _file_key(path)
    fd = os.open(path, os.O_RDONLY)
    try:
        return _build(fd, os.fstat(fd).st_size, key, path)
    except mcapio.McapFormatError as exc:
        raise RecordingCorrupt(f"recording {path} is corrupt: {exc}") from None
    finally:
        os.close(fd)


def _build(fd: int, size: int, key: str, path: Path) -> FrameIndex:
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    decoders: dict[int, Any] = {}
    frames: dict[int, dict[str, Any]] = {}
    chunks: list[mcapio.ChunkLoc] = []
    sent: list[tuple[int, float, float]] = []
    states: list[tuple[int, int, bool, bool, str | None]] = []
    events: list[dict[str, Any]] = []
    metadata: dict[str, dict[str, str]] = {}
    topic_counts: dict[int, int] = {}
    geometry: list[Any] = []
    saw_end = False

    def decode(ch: int, data: memoryview) -> Any:
        if ch not in decoders:
            c = channels[ch]
            decoders[ch] = _decoder(schemas[c.schema_id], c.message_encoding)
        return decoders[ch](bytes(data))

    def on_message(ci: int, buf: bytes, m: mcapio.ChunkMessage) -> None:
        topic_counts[m.channel_id] = topic_counts.get(m.channel_id, 0) + 1
        topic = channels[m.channel_id].topic
        data = memoryview(buf)[m.data_offset : m.data_offset + m.data_length]
        if topic == TOPIC_COLOR:
            frames.setdefault(m.log_time, {})["color"] = (ci, m.data_offset, m.data_length)
        elif topic in (TOPIC_DEPTH, TOPIC_DEPTH_LEGACY):
            frames.setdefault(m.log_time, {})["depth"] = (ci, m.data_offset, m.data_length)
            if not geometry:
                _, h, w, enc, big, _step, _px = mcapio.raw_image(data)
                geometry.append((h, w, enc, big))
        elif topic == TOPIC_FRAME:
            msg = decode(m.channel_id, data)
            frames.setdefault(m.log_time, {})["info"] = (
                int(msg.frame_seq), int(msg.cmd_seq), float(msg.linear), float(msg.angular), str(msg.mode))
            # Recordings from before the expert label (or without an expert) have none: NaN.
            frames[m.log_time]["expert"] = float(getattr(msg, "expert_angular", math.nan))
        elif topic == TOPIC_APPLIED:
            msg = decode(m.channel_id, data)
            frames.setdefault(m.log_time, {})["applied"] = (float(msg.twist.linear.x), float(msg.twist.angular.z))
        elif topic == TOPIC_SENT:
            msg = decode(m.channel_id, data)
            sent.append((m.log_time, float(msg.twist.linear.x), float(msg.twist.angular.z)))
        elif topic in (TOPIC_STATE, TOPIC_EVENTS):
            try:
                obj = json.loads(decode(m.channel_id, data).data)
            except (ValueError, AttributeError):
                return
            if not isinstance(obj, dict):
                return
            if topic == TOPIC_STATE:
                states.append((m.log_time, int(obj.get("collisions") or 0), bool(obj.get("in_collision")),
                               bool(obj.get("watchdog_ok")), obj.get("stop_reason")))
            else:
                events.append({"t_ns": m.log_time, **obj})

    for rec in mcapio.walk(fd, size):
        if rec.schema is not None:
            schemas[rec.schema.id] = rec.schema
        elif rec.channel is not None:
            channels[rec.channel.id] = rec.channel
        elif rec.metadata is not None:
            metadata[rec.metadata.name] = dict(rec.metadata.metadata)
        elif rec.chunk is not None:
            ci = len(chunks)
            chunks.append(rec.chunk)
            buf = mcapio.read_chunk(fd, rec.chunk)
            for opcode, obj in mcapio.chunk_records(buf):
                if isinstance(obj, mcapio.ChunkMessage):
                    if obj.channel_id not in channels:
                        raise mcapio.McapFormatError(f"message on unknown channel {obj.channel_id}")
                    on_message(ci, buf, obj)
                elif opcode == 0x03:
                    schemas[obj.id] = obj  # type: ignore[attr-defined]
                else:
                    channels[obj.id] = obj  # type: ignore[attr-defined]
    saw_end = _has_footer(fd, size)

    by_topic = {c.topic: c for c in channels.values()}
    missing = [t for t in (TOPIC_COLOR,) if t not in by_topic]
    if TOPIC_DEPTH not in by_topic and TOPIC_DEPTH_LEGACY not in by_topic:
        missing.append(TOPIC_DEPTH)
    if TOPIC_FRAME not in by_topic and TOPIC_APPLIED not in by_topic:
        missing.append(f"{TOPIC_FRAME} (or {TOPIC_APPLIED})")
    if missing:
        have = sorted(by_topic) or ["no topics at all"]
        raise MissingTopics(f"recording {path} lacks {', '.join(missing)}; it has {', '.join(have)}."
                            " Use `steerlab sessions import` with a topic mapping for other layouts")
    rows: list[tuple[int | float, ...]] = []  # one per frame, the columns of _ARRAYS[:12]
    experts: list[float] = []
    incomplete = 0
    for t in sorted(frames):
        f = frames[t]
        if "color" not in f or "depth" not in f or ("info" not in f and "applied" not in f):
            incomplete += 1
            continue
        if "info" in f:
            fseq, cseq, lin, ang, mode = f["info"]
        else:
            fseq, cseq, (lin, ang), mode = len(rows), 0, f["applied"], "teleop"
        rows.append((fseq, t, cseq, lin, ang, MODES.index(mode) if mode in MODES else 1, *f["color"], *f["depth"]))
        experts.append(f.get("expert", math.nan))
    if not rows:
        raise MissingTopics(f"recording {path} holds no complete frame (color, depth and label at one capture time)")
    cols = list(zip(*rows))
    arrays: dict[str, np.ndarray] = {}
    for name, col, dt in zip(_ARRAYS[:12], cols, ("i8", "i8", "i8", "f8", "f8", "i1", "i4", "i8", "i8", "i4", "i8", "i8")):
        arrays[name] = np.asarray(col, dtype=dt)
    arrays["chunk_offset"] = np.asarray([c.data_offset for c in chunks], "i8")
    arrays["chunk_length"] = np.asarray([c.data_length for c in chunks], "i8")
    arrays["chunk_usize"] = np.asarray([c.uncompressed_size for c in chunks], "i8")
    arrays["chunk_crc"] = np.asarray([c.crc for c in chunks], "u4")
    arrays["chunk_comp"] = np.asarray([{"": 0, "zstd": 1, "lz4": 2}.get(c.compression, 9) for c in chunks], "i1")
    s = sorted(sent)
    arrays["sent_ns"] = np.asarray([x[0] for x in s], "i8")
    arrays["sent_linear"] = np.asarray([x[1] for x in s], "f8")
    arrays["sent_angular"] = np.asarray([x[2] for x in s], "f8")
    st = sorted(states, key=lambda x: x[0])
    arrays["state_ns"] = np.asarray([x[0] for x in st], "i8")
    arrays["state_collisions"] = np.asarray([x[1] for x in st], "i8")
    arrays["state_in_collision"] = np.asarray([x[2] for x in st], bool)
    arrays["state_watchdog_ok"] = np.asarray([x[3] for x in st], bool)
    arrays["expert_angular"] = np.asarray(experts, "f8")
    h, w, enc, _big = geometry[0]
    topics = {channels[ch].topic: {"schema": schemas[channels[ch].schema_id].name if channels[ch].schema_id in schemas
                                   else "", "messages": n} for ch, n in topic_counts.items()}
    return FrameIndex(arrays=arrays, width=int(w), height=int(h), depth_encoding=enc, metadata=metadata,
                      topics=topics, state_stop=[x[4] for x in st], events=sorted(events, key=lambda e: e["t_ns"]),
                      truncated=not saw_end, incomplete_frames=incomplete, key=key)


def _has_footer(fd: int, size: int) -> bool:
    return size >= 16 and os.pread(fd, 8, size - 8) == mcapio.MAGIC


def load_index(recording: Path, cache_dir: Path | None) -> FrameIndex:
    """The recording's index: from the cache when it matches the file, else built (and cached)."""
    recording = Path(recording)
    if not recording.exists():
        raise RecordingMissing(f"recording {recording} does not exist")
    cache = None if cache_dir is None else Path(cache_dir) / f"{recording.stem}.frames.npz"
    if cache is not None and cache.exists():
        try:
            idx = FrameIndex.load(cache)
            if idx.key == _file_key(recording):
                return idx
        except (OSError, ValueError, KeyError, TypeError):
            pass  # a stale or damaged cache is rebuilt
    idx = build_index(recording)
    if cache is not None:
        try:
            idx.save(cache)
        except OSError:
            pass  # a read-only data directory still works, just slower
    return idx


class FrameReader:
    """Random access to the frames of one recording. Thread-safe; keeps the last chunks."""

    def __init__(self, path: Path, index: FrameIndex, cache_chunks: int = 6) -> None:
        self.path = Path(path)
        self.index = index
        try:
            self.fd = os.open(self.path, os.O_RDONLY)
        except FileNotFoundError:
            raise RecordingMissing(f"recording {self.path} does not exist") from None
        self._cache: OrderedDict[int, bytes | memoryview] = OrderedDict()
        self._cache_chunks = cache_chunks
        self._lock = threading.Lock()

    def _loc(self, ci: int) -> mcapio.ChunkLoc:
        a = self.index.arrays
        comp = {0: "", 1: "zstd", 2: "lz4"}.get(int(a["chunk_comp"][ci]), "?")
        return mcapio.ChunkLoc(int(a["chunk_offset"][ci]), int(a["chunk_length"][ci]), comp,
                               int(a["chunk_usize"][ci]), 0, 0, int(a["chunk_crc"][ci]))

    def chunk(self, ci: int, keep: bool = True, into: bytearray | None = None) -> bytes | memoryview:
        """Uncompressed chunk ``ci``; ``keep=False`` bypasses the cache (bulk reads), and may
        decompress ``into`` a buffer of the caller's (see :func:`mcapio.read_chunk`)."""
        with self._lock:
            buf = self._cache.get(ci)
            if buf is not None:
                self._cache.move_to_end(ci)
                return buf
        try:
            buf = mcapio.read_chunk(self.fd, self._loc(ci), None if keep else into)
        except mcapio.McapFormatError as exc:
            raise RecordingCorrupt(f"recording {self.path}: {exc}") from None
        if keep:
            with self._lock:
                self._cache[ci] = buf
                while len(self._cache) > self._cache_chunks:
                    self._cache.popitem(last=False)
        return buf

    def _check(self, i: int) -> int:
        if not 0 <= i < self.index.n:
            raise IndexError(f"frame {i} outside 0..{self.index.n - 1}")
        return int(i)

    def color_jpeg(self, i: int, buf: bytes | memoryview | None = None) -> bytes:
        """The color frame exactly as recorded (JPEG bytes)."""
        a = self.index.arrays
        i = self._check(i)
        buf = buf if buf is not None else self.chunk(int(a["color_chunk"][i]))
        off, n = int(a["color_off"][i]), int(a["color_len"][i])
        return bytes(mcapio.compressed_image(memoryview(buf)[off : off + n])[2])

    def depth_mm(self, i: int, buf: bytes | memoryview | None = None) -> np.ndarray:
        """The depth frame as a read-only (H, W) uint16 array of millimetres."""
        a = self.index.arrays
        i = self._check(i)
        buf = buf if buf is not None else self.chunk(int(a["depth_chunk"][i]))
        off, n = int(a["depth_off"][i]), int(a["depth_len"][i])
        _, h, w, enc, big, step, px = mcapio.raw_image(memoryview(buf)[off : off + n])
        if enc != "16UC1" or step != 2 * w or len(px) < h * step:
            raise RecordingCorrupt(f"frame {i}: depth is {enc} {w}x{h} step {step}, expected 16UC1")
        return np.frombuffer(px, dtype=">u2" if big else "<u2", count=h * w).reshape(h, w)

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
        self._cache.clear()

    def __enter__(self) -> FrameReader:  # noqa: PYI034
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
