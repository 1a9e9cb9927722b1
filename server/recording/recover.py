"""Recovery of an MCAP file that a crash left without its summary and footer.

The writer's chunks each hold whole framesets and are handed to the kernel as they close,
so after a ``kill -9`` the file is a valid MCAP prefix followed by, at most, a partial chunk.
:func:`recover_file` streams the records with mcap's :class:`StreamReader` (chunk CRCs on)
until the first record that is cut off or fails its CRC, copies every complete schema,
channel, message and metadata record into a new file, adds a ``recovered`` event and a
``steerlab.recovery`` metadata record, and swaps it in atomically. The original bytes are
kept, hard-linked as ``<id>.mcap.crashed`` next to it: recovery never loses data.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Iterator

from server.durable import fsync_dir
from server.recording import ros2msgs as m

CRASHED_SUFFIX = ".crashed"


class FileBusy(RuntimeError):
    """Another writer holds the file's lock: the session is live, not crashed."""


@dataclass
class Recovery:
    """What :func:`recover_file` did."""

    path: Path
    crashed_path: Path | None  # None when the file was already complete (nothing rewritten)
    messages: int
    original_bytes: int
    good_bytes: int  # bytes of the original up to the end of the last complete record
    stop_reason: str
    in_place: bool = False  # the disk was full: the unreadable tail was cut off and a footer added


MCAP_MAGIC = b"\x89MCAP0\r\n"


def _lock_or_busy(f: IO[bytes]) -> None:
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise FileBusy("file is locked by a live recorder") from None


def is_complete(path: Path) -> bool:
    """True if the file ends with a footer and the closing magic (a cleanly finished MCAP)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            f.seek(-8, os.SEEK_END)
            if f.read(8) != b"\x89MCAP0\r\n":
                return False
            f.seek(0)
            return make_reader(f).get_summary() is not None
    except Exception:  # noqa: BLE001 - any failure to read a summary means "not cleanly finished"
        return False


def _unique(path: Path) -> Path:
    if not path.exists():
        return path
    n = 1
    while path.with_name(f"{path.name}.{n}").exists():
        n += 1
    return path.with_name(f"{path.name}.{n}")


def recover_file(path: Path) -> Recovery:
    """Rewrite the complete part of a crashed recording at ``path``; see the module docstring."""
    path = Path(path)
    original_bytes = path.stat().st_size
    with open(path, "rb") as src:
        _lock_or_busy(src)
        if is_complete(path):
            return Recovery(path, None, -1, original_bytes, original_bytes, "complete")
        tmp = path.with_name(path.name + ".recovering")
        try:
            messages, good, stop_reason = _copy_complete(src, tmp, original_bytes, path)
        except OSError as exc:
            # No room for a copy (the disk filled up while recording): finish the file in place.
            tmp.unlink(missing_ok=True)
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            messages, good, stop_reason = finish_in_place(path, original_bytes, f"disk full: {exc.strerror}")
            return Recovery(path, None, messages, original_bytes, good, stop_reason, in_place=True)
        crashed = _unique(path.with_name(path.name + CRASHED_SUFFIX))
        os.link(path, crashed)  # keep the original bytes under a second name before the swap
        os.replace(tmp, path)
        fsync_dir(path.parent)
    return Recovery(path, crashed, messages, original_bytes, good, stop_reason)


@dataclass
class _Prefix:
    """Where the complete records of a file end, and why reading stopped there."""

    good: int = len(MCAP_MAGIC)
    stop_reason: str = "end of file"


def _complete_records(f: IO[bytes], prefix: _Prefix) -> Iterator[list[Any]]:
    """Each complete top-level record of ``f`` in order, as a list (a chunk's records, CRC-checked
    and unpacked whole before any is yielded: all or nothing), keeping ``prefix.good`` at the end
    of the last one; stops at the first record that is cut off or corrupt, saying why."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader, breakup_chunk

    it = StreamReader(f, emit_chunks=True, validate_crcs=True).records
    while True:
        try:
            record = next(it)
            inner = breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else [record]
        except StopIteration:
            return
        except Exception as exc:  # noqa: BLE001 - truncated (EndOfFile, struct.error) or corrupt (CRC, zstd)
            prefix.stop_reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            return
        prefix.good = f.tell()
        yield inner


def _copy_complete(src: IO[bytes], tmp: Path, original_bytes: int, path: Path) -> tuple[int, int, str]:
    """Copy every complete record of ``src`` into a finished MCAP at ``tmp``."""
    from mcap.records import Channel, Header, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    with open(tmp, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        topics: dict[str, int] = {}
        started = False
        messages, last_ns = 0, 0
        prefix = _Prefix()
        for inner in _complete_records(src, prefix):
            for rec in inner:
                if isinstance(rec, Header):
                    writer.start(profile=rec.profile, library=f"{rec.library} + steerlab-recover")
                    started = True
                elif isinstance(rec, Schema) and rec.id not in schema_ids:
                    schema_ids[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel) and rec.id not in channel_ids:
                    cid = writer.register_channel(
                        rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0), rec.metadata
                    )
                    channel_ids[rec.id] = cid
                    topics[rec.topic] = cid
                elif isinstance(rec, Message) and rec.channel_id in channel_ids:
                    writer.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                    messages += 1
                    last_ns = max(last_ns, rec.log_time)
                elif isinstance(rec, Metadata):
                    writer.add_metadata(rec.name, dict(rec.metadata))
        good, stop_reason = prefix.good, prefix.stop_reason
        if not started:
            out.close()
            tmp.unlink(missing_ok=True)
            raise ValueError(f"{path} has no readable MCAP header ({stop_reason})")
        info = {
            "type": "recovered",
            "messages": messages,
            "original_bytes": original_bytes,
            "kept_bytes": good,
            "stop_reason": stop_reason,
        }
        events = topics.get(m.TOPIC_EVENTS)
        if events is None:
            sid = writer.register_schema("std_msgs/msg/String", "ros2msg", m.MSGDEFS["std_msgs/msg/String"].encode())
            events = writer.register_channel(m.TOPIC_EVENTS, "cdr", sid)
        writer.add_message(events, last_ns, m.encode_string_cdr(json.dumps(info)), last_ns)
        writer.add_metadata(m.METADATA_RECOVERY, {k: str(v) for k, v in info.items()})
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
    return messages, good, stop_reason


def _valid_prefix(path: Path) -> tuple[int, int, str, int, int | None]:
    """(end offset of the last complete record, messages, stop reason, last log time, events
    channel id) of an unfinished file, reading only."""
    from mcap.records import Channel, Message

    messages, last_ns, events = 0, 0, None
    prefix = _Prefix()
    with open(path, "rb") as f:
        for inner in _complete_records(f, prefix):
            for rec in inner:
                if isinstance(rec, Message):
                    messages += 1
                    last_ns = max(last_ns, rec.log_time)
                elif isinstance(rec, Channel) and rec.topic == m.TOPIC_EVENTS:
                    events = rec.id
    return prefix.good, messages, prefix.stop_reason, last_ns, events


def finish_in_place(path: Path, original_bytes: int, why: str) -> tuple[int, int, str]:
    """Cut ``path`` after its last complete record and close it with a ``recovered`` event, a
    ``steerlab.recovery`` record and a footer (no summary: readers scan it linearly).

    Only for a full disk, where a copy cannot be written: it needs a few hundred bytes, and
    cutting the partial chunk frees more than that.
    """
    from mcap.data_stream import RecordBuilder
    from mcap.records import DataEnd, Footer, Message, Metadata

    good, messages, stop_reason, last_ns, events = _valid_prefix(path)
    info = {"type": "recovered", "messages": messages, "original_bytes": original_bytes, "kept_bytes": good,
            "stop_reason": stop_reason, "in_place": True, "why": why}
    b = RecordBuilder()
    if events is not None:
        Message(events, last_ns, m.encode_string_cdr(json.dumps(info)), last_ns, 0).write(b)
    Metadata(m.METADATA_RECOVERY, {k: str(v) for k, v in info.items()}).write(b)
    DataEnd(0).write(b)
    Footer(0, 0, 0).write(b)
    b.write(MCAP_MAGIC)
    tail = b.end()
    with open(path, "r+b") as f:
        f.truncate(good)
        f.seek(good)
        f.write(tail)
        f.flush()
        os.fsync(f.fileno())
    return messages, good, stop_reason
