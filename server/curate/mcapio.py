"""Low-level MCAP reading with file offsets: the records of a file, the records inside a chunk.

mcap's own readers hand out decoded messages but not where they live in the file, and random
access by frame needs exactly that: (chunk offset, message offset inside the uncompressed
chunk). This module walks the record framing of the MCAP spec (opcode u8, length u64,
content) and uses mcap's record classes to parse schema, channel and metadata records. It also
works on a file without a summary or footer (a recording still being written, or cut short).

It also holds the two CDR layouts on the hot path, ``sensor_msgs/Image`` and
``sensor_msgs/CompressedImage``, read with the one CDR reader (:mod:`robot_agent.backends.cdr`)
into a view of the pixel bytes, so that a frame fetch never copies 100 KB of pixels.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import overload

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Metadata, Schema

from robot_agent.backends.cdr import CdrError, CdrReader, Header

MAGIC = b"\x89MCAP0\r\n"
_HEAD = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQI")
_MSG_HEAD = struct.Struct("<HIQQ")


class McapFormatError(ValueError):
    """The bytes are not a readable MCAP file (bad magic, impossible lengths, bad chunk)."""


@dataclass(frozen=True)
class ChunkLoc:
    """Where one chunk's compressed records are in the file."""

    data_offset: int
    data_length: int
    compression: str
    uncompressed_size: int
    start_ns: int
    end_ns: int
    crc: int = 0  # CRC-32 of the uncompressed records; 0 = not recorded


@dataclass(frozen=True)
class TopRecord:
    """A record outside chunks: a chunk, a schema, a channel or a metadata record."""

    opcode: int
    offset: int
    chunk: ChunkLoc | None = None
    schema: Schema | None = None
    channel: Channel | None = None
    metadata: Metadata | None = None


def _parse(cls: type, content: bytes) -> object:
    """One record's body; a damaged one (bad UTF-8, lengths past its end) is McapFormatError."""
    try:
        return cls.read(ReadDataStream(io.BytesIO(content)))  # type: ignore[attr-defined]
    except (ValueError, EOFError, struct.error, IndexError) as exc:
        raise McapFormatError(f"damaged {cls.__name__} record: {exc}") from None


def walk(fd: int, file_size: int) -> Iterator[TopRecord]:
    """Yield the records of the data section up to DataEnd/Footer or the end of a truncated file.

    A record cut off by the end of the file ends the walk silently (it is the unfinished tail of
    a recording); anything else malformed raises McapFormatError.
    """
    if os.pread(fd, 8, 0) != MAGIC:
        raise McapFormatError("not an MCAP file (bad magic)")
    pos = 8
    while pos + _HEAD.size <= file_size:
        opcode, length = _HEAD.unpack(os.pread(fd, _HEAD.size, pos))
        body = pos + _HEAD.size
        if body + length > file_size:
            return  # truncated tail
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            return
        if opcode == Opcode.CHUNK:
            head = os.pread(fd, _CHUNK_HEAD.size + 4, body)
            start, end, usize, _crc = _CHUNK_HEAD.unpack_from(head)
            (clen,) = struct.unpack_from("<I", head, _CHUNK_HEAD.size)
            if clen > 64:
                raise McapFormatError(f"chunk at offset {pos}: compression name of {clen} bytes")
            p = body + _CHUNK_HEAD.size + 4
            compression = os.pread(fd, clen, p).decode("ascii", "replace")
            p += clen
            (dlen,) = struct.unpack("<Q", os.pread(fd, 8, p))
            p += 8
            if p + dlen > body + length:
                raise McapFormatError(f"chunk at offset {pos}: data overruns its record")
            yield TopRecord(opcode, pos, chunk=ChunkLoc(p, dlen, compression, usize, start, end, _crc))
        elif opcode == Opcode.SCHEMA:
            yield TopRecord(opcode, pos, schema=_parse(Schema, os.pread(fd, length, body)))  # type: ignore[arg-type]
        elif opcode == Opcode.CHANNEL:
            yield TopRecord(opcode, pos, channel=_parse(Channel, os.pread(fd, length, body)))  # type: ignore[arg-type]
        elif opcode == Opcode.METADATA:
            yield TopRecord(opcode, pos, metadata=_parse(Metadata, os.pread(fd, length, body)))  # type: ignore[arg-type]
        pos = body + length


def _zstd_into(data: bytes, into: memoryview) -> int:
    """Decompress a zstd frame into ``into``; the bytes written, or one more than fit if it holds more."""
    import zstandard

    n = 0
    with zstandard.ZstdDecompressor().stream_reader(data) as reader:
        while n < len(into):
            k = reader.readinto(into[n:])
            if not k:
                return n
            n += k
        return n + len(reader.read(1))


def _decompress(fd: int, loc: ChunkLoc, into: bytearray | None = None) -> bytes | memoryview:
    data = os.pread(fd, loc.data_length, loc.data_offset)
    if len(data) != loc.data_length:
        raise McapFormatError(f"chunk at {loc.data_offset} is cut short")
    try:
        if loc.compression == "zstd":
            import zstandard

            if into is not None and len(into) >= loc.uncompressed_size:
                view = memoryview(into)[: loc.uncompressed_size]
                n = _zstd_into(data, view)
                if n != loc.uncompressed_size:
                    raise McapFormatError(f"chunk at {loc.data_offset}: {n} bytes or more, header says {loc.uncompressed_size}")
                return view
            return zstandard.ZstdDecompressor().decompress(data, max_output_size=loc.uncompressed_size)
        if loc.compression == "lz4":
            import lz4.frame

            chunk: bytes = lz4.frame.decompress(data)
            return chunk
    except McapFormatError:
        raise
    except Exception as exc:  # noqa: BLE001 - zstandard.ZstdError, RuntimeError from lz4
        raise McapFormatError(f"chunk at {loc.data_offset} cannot be decompressed: {exc}") from None
    if loc.compression != "":
        raise McapFormatError(f"unsupported chunk compression {loc.compression!r}")
    return data


@overload
def read_chunk(fd: int, loc: ChunkLoc, into: None = None) -> bytes: ...
@overload
def read_chunk(fd: int, loc: ChunkLoc, into: bytearray | None) -> bytes | memoryview: ...
def read_chunk(fd: int, loc: ChunkLoc, into: bytearray | None = None) -> bytes | memoryview:
    """The uncompressed records of a chunk (zstd, lz4 or none), checked against its CRC-32.

    zstd frames written without a checksum decompress garbage without complaint, so the CRC
    is the only way to notice a damaged chunk. With ``into`` (at least the chunk's uncompressed
    size), a zstd chunk is decompressed into it and a view of it returned: bulk readers reuse
    their buffers instead of faulting in fresh pages for every chunk.
    """
    out = _decompress(fd, loc, into)
    if len(out) != loc.uncompressed_size:
        raise McapFormatError(f"chunk at {loc.data_offset}: {len(out)} bytes, header says {loc.uncompressed_size}")
    if loc.crc and zlib.crc32(out) != loc.crc:
        raise McapFormatError(f"chunk at {loc.data_offset} fails its CRC check (damaged)")
    return out


@dataclass(frozen=True)
class ChunkMessage:
    channel_id: int
    log_time: int
    publish_time: int
    data_offset: int  # in the uncompressed chunk
    data_length: int


def chunk_records(buf: bytes) -> Iterator[tuple[int, object]]:
    """Yield (opcode, Schema | Channel | ChunkMessage) for the records inside an uncompressed chunk."""
    pos, n = 0, len(buf)
    while pos + _HEAD.size <= n:
        opcode, length = _HEAD.unpack_from(buf, pos)
        body = pos + _HEAD.size
        if body + length > n:
            raise McapFormatError(f"record at {pos} overruns its chunk")
        if opcode == Opcode.MESSAGE:
            if length < _MSG_HEAD.size:
                raise McapFormatError(f"message record at {pos} is too short")
            ch, _seq, log_time, pub = _MSG_HEAD.unpack_from(buf, body)
            yield opcode, ChunkMessage(ch, log_time, pub, body + _MSG_HEAD.size, length - _MSG_HEAD.size)
        elif opcode == Opcode.SCHEMA:
            yield opcode, _parse(Schema, buf[body : body + length])
        elif opcode == Opcode.CHANNEL:
            yield opcode, _parse(Channel, buf[body : body + length])
        pos = body + length


# -- CDR of images ---------------------------------------------------------------------------


def compressed_image(data: memoryview) -> tuple[int, str, memoryview]:
    """(stamp ns, format, image bytes) of a CDR ``sensor_msgs/msg/CompressedImage``."""
    try:
        c = CdrReader(data)
        stamp = Header.read(c).stamp_ns
        return stamp, c.string(), c.bytes_view()
    except CdrError as exc:
        raise McapFormatError(f"bad CompressedImage: {exc}") from None


def raw_image(data: memoryview) -> tuple[int, int, int, str, int, int, memoryview]:
    """(stamp ns, height, width, encoding, is_bigendian, step, pixels) of a CDR ``sensor_msgs/msg/Image``."""
    try:
        c = CdrReader(data)
        stamp = Header.read(c).stamp_ns
        height, width = int(c.prim("I")), int(c.prim("I"))
        encoding = c.string()
        big, step = int(c.prim("B")), int(c.prim("I"))
        return stamp, height, width, encoding, big, step, c.bytes_view()
    except CdrError as exc:
        raise McapFormatError(f"bad Image: {exc}") from None
