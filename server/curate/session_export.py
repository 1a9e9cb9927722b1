"""Export a session with its edits applied as a new MCAP file; the original is never touched.

- Trim: everything outside the kept time span (first to last kept capture) is left out, on
  every topic but ``/tf_static`` (a static transform holds for the whole file).
- Exclude: the frames in an excluded range are removed from every per-frame topic (color,
  depth, camera info, ``/steerlab/frame``, ``/cmd_vel/applied``); continuous streams (commands
  sent, states, events) inside the kept span stay, as they happened.
- Relabel: ``/cmd_vel/applied`` ``angular.z`` and ``/steerlab/frame`` ``angular`` of the
  relabelled frames carry the new level; every other byte of every kept message is copied.

The file gets an extra ``steerlab.export`` metadata record naming the source and the edits, is
written to a temporary name and renamed when complete.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from server.curate import mcapio
from server.curate.edit_rules import Edit, Effective
from server.curate.frames import PER_FRAME_TOPICS, FrameIndex, RecordingCorrupt
from server.recording.ros2msgs import TOPIC_APPLIED, TOPIC_FRAME, TOPIC_TF_STATIC
from server.recording.ros2writer import library_string

METADATA_EXPORT = "steerlab.export"
_STALE_METADATA = {"steerlab.summary"}  # counts of the original file, wrong for the export


class ExportError(RuntimeError):
    """The export cannot be written (no frames left, output exists...)."""


@dataclass
class ExportResult:
    path: Path
    frames: int
    messages: int
    bytes: int

    def to_dict(self) -> dict[str, Any]:
        return {"path": str(self.path), "frames": self.frames, "messages": self.messages, "bytes": self.bytes}


def _relabeler(schema: Any, encoding: str) -> Callable[[bytes, float], bytes]:
    """A function re-encoding a FrameInfo or TwistStamped message with a new angular velocity."""
    from mcap_ros2._dynamic import (
        serialize_dynamic,  # mcap_ros2's own encoder (its Writer uses it)
    )
    from mcap_ros2.decoder import DecoderFactory

    decode = DecoderFactory().decoder_for(encoding, schema)
    if decode is None:
        raise RecordingCorrupt(f"no {encoding} decoder for schema {schema.name!r}")
    encode = serialize_dynamic(schema.name, schema.data.decode("utf-8"))[schema.name]

    def to_dict(obj: Any) -> Any:
        if hasattr(obj, "__slots__"):
            return {k: to_dict(getattr(obj, k)) for k in obj.__slots__}
        if isinstance(obj, list):
            return [to_dict(x) for x in obj]
        return obj

    def relabel(data: bytes, angular: float) -> bytes:
        msg = to_dict(decode(data))
        if "twist" in msg:
            msg["twist"]["angular"]["z"] = float(angular)
        else:
            msg["angular"] = float(angular)
        return encode(msg)

    return relabel


def export_session(
    source: Path,
    index: FrameIndex,
    effective: Effective,
    edits: list[Edit],
    dest: Path,
    session_id: str,
    software_version: str = "",
    overwrite: bool = False,
) -> ExportResult:
    """Write ``dest``: the recording ``source`` with ``effective`` (from ``edits``) applied."""
    from mcap.writer import CompressionType, Writer

    dest = Path(dest)
    if dest.resolve() == Path(source).resolve():
        raise ExportError("the export may not overwrite its source recording")
    if dest.exists() and not overwrite:
        raise ExportError(f"{dest} already exists")
    kept = effective.indices
    if len(kept) == 0:
        raise ExportError("the edits remove every frame; there is nothing to export")
    t_lo, t_hi = int(index.capture_ns[kept[0]]), int(index.capture_ns[kept[-1]])
    frame_at = {int(t): i for i, t in enumerate(index.capture_ns.tolist())}
    relabel_to = {i: float(effective.labels[i]) for i in kept.tolist()
                  if effective.relabeled[i] and abs(effective.labels[i] - index.angular[i]) > 1e-9}
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.{os.getpid()}.part")
    messages = 0
    fd = os.open(source, os.O_RDONLY)
    try:
        with open(tmp, "wb") as out:
            w = Writer(out, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
            w.start(profile="ros2", library=library_string("export"))
            schemas: dict[int, Any] = {}
            channels: dict[int, Any] = {}
            new_schema: dict[int, int] = {}
            new_channel: dict[int, int] = {}
            relabelers: dict[int, Callable[[bytes, float], bytes]] = {}
            metadata: list[tuple[str, dict[str, str]]] = []

            def channel_id(ch: int) -> int:
                if ch not in new_channel:
                    c = channels[ch]
                    if c.schema_id and c.schema_id not in new_schema:
                        s = schemas[c.schema_id]
                        new_schema[c.schema_id] = w.register_schema(s.name, s.encoding, s.data)
                    new_channel[ch] = w.register_channel(c.topic, c.message_encoding, new_schema.get(c.schema_id, 0),
                                                         dict(c.metadata))
                return new_channel[ch]

            for rec in mcapio.walk(fd, os.fstat(fd).st_size):
                if rec.schema is not None:
                    schemas[rec.schema.id] = rec.schema
                elif rec.channel is not None:
                    channels[rec.channel.id] = rec.channel
                elif rec.metadata is not None and rec.metadata.name not in _STALE_METADATA:
                    metadata.append((rec.metadata.name, dict(rec.metadata.metadata)))
                elif rec.chunk is not None:
                    buf = mcapio.read_chunk(fd, rec.chunk)
                    for opcode, obj in mcapio.chunk_records(buf):
                        if opcode == 0x03:
                            schemas[obj.id] = obj  # type: ignore[attr-defined]
                            continue
                        if opcode == 0x04:
                            channels[obj.id] = obj  # type: ignore[attr-defined]
                            continue
                        m: mcapio.ChunkMessage = obj  # type: ignore[assignment]
                        topic = channels[m.channel_id].topic
                        if topic in PER_FRAME_TOPICS:
                            i = frame_at.get(m.log_time)
                            if i is None or not effective.keep[i]:
                                continue
                        elif topic != TOPIC_TF_STATIC and not t_lo <= m.log_time <= t_hi:
                            continue
                        data = buf[m.data_offset : m.data_offset + m.data_length]
                        if topic in (TOPIC_FRAME, TOPIC_APPLIED) and i in relabel_to:
                            if m.channel_id not in relabelers:
                                c = channels[m.channel_id]
                                relabelers[m.channel_id] = _relabeler(schemas[c.schema_id], c.message_encoding)
                            data = relabelers[m.channel_id](data, relabel_to[i])
                        w.add_message(channel_id(m.channel_id), m.log_time, data, m.publish_time, messages)
                        messages += 1
            for name, meta in metadata:
                w.add_metadata(name, meta)
            w.add_metadata(METADATA_EXPORT, {
                "source_session": session_id,
                "source_file": Path(source).name,
                "edits": json.dumps([e.to_dict() for e in edits], separators=(",", ":")),
                "frames": str(len(kept)),
                "recorded_frames": str(index.n),
                "exported_at": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
                "software_version": software_version,
            })  # fmt: skip
            w.finish()
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, dest)
    except mcapio.McapFormatError as exc:
        raise RecordingCorrupt(f"recording {source} is corrupt: {exc}") from None
    finally:
        os.close(fd)
        if tmp.exists():
            tmp.unlink()
    return ExportResult(dest, len(kept), messages, dest.stat().st_size)
