"""A small ROS 2 CDR (XCDR1, little-endian) codec for the few messages steerlab exchanges.

zenoh-bridge-ros2dds forwards DDS samples verbatim: each Zenoh payload is the CDR bytes a
ROS 2 node would put on the wire, starting with the 4-byte encapsulation header
``00 01 00 00`` (CDR, little-endian). This module writes and reads exactly that for
``geometry_msgs/msg/Twist``, ``TwistStamped``, ``sensor_msgs/msg/Image``,
``CompressedImage`` and ``CameraInfo``, so the agent needs no ROS installation.

Alignment rule: a primitive of size n starts at an offset (counted after the 4-byte
header) that is a multiple of n; strings are a u32 length that counts a trailing NUL,
the bytes and the NUL; sequences are a u32 count followed by the elements.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

ENCAPSULATION_LE = b"\x00\x01\x00\x00"
MAX_STRING = 4096
MAX_SEQUENCE_BYTES = 64 * 1024 * 1024


class CdrError(ValueError):
    """The bytes are not a well-formed CDR message of the expected type."""


class CdrWriter:
    """Append-only CDR encoder with alignment relative to the end of the header."""

    def __init__(self) -> None:
        self.buf = bytearray(ENCAPSULATION_LE)

    def _align(self, n: int) -> None:
        pad = (-(len(self.buf) - 4)) % n
        self.buf += b"\x00" * pad

    def prim(self, fmt: str, value: float | int) -> None:
        size = struct.calcsize(fmt)
        self._align(size)
        self.buf += struct.pack("<" + fmt, value)

    def string(self, text: str) -> None:
        raw = text.encode("utf-8") + b"\x00"
        self.prim("I", len(raw))
        self.buf += raw

    def bytes_seq(self, data: bytes | memoryview | np.ndarray) -> None:
        raw = data.tobytes() if isinstance(data, np.ndarray) else bytes(data)
        self.prim("I", len(raw))
        self.buf += raw

    def f64_array(self, values: list[float] | np.ndarray, fixed: int | None = None) -> None:
        vals = np.asarray(values, dtype="<f8").ravel()
        if fixed is None:
            self.prim("I", len(vals))
        elif len(vals) != fixed:
            raise ValueError(f"expected {fixed} values, got {len(vals)}")
        if len(vals):
            self._align(8)
            self.buf += vals.tobytes()

    def finish(self) -> bytes:
        return bytes(self.buf)


class CdrReader:
    """Bounds-checked CDR decoder; every failure is a :class:`CdrError`."""

    def __init__(self, payload: bytes | memoryview) -> None:
        self.buf = memoryview(payload)
        if len(self.buf) < 4:
            raise CdrError("shorter than the encapsulation header")
        if bytes(self.buf[:2]) != b"\x00\x01":
            raise CdrError(f"unsupported encapsulation {bytes(self.buf[:4]).hex()} (need CDR little-endian)")
        self.pos = 4

    def _take(self, n: int) -> memoryview:
        if n < 0 or self.pos + n > len(self.buf):
            raise CdrError(f"needed {n} bytes at {self.pos}, have {len(self.buf) - self.pos}")
        out = self.buf[self.pos : self.pos + n]
        self.pos += n
        return out

    def _align(self, n: int) -> None:
        self._take((-(self.pos - 4)) % n)

    def prim(self, fmt: str) -> float | int:
        size = struct.calcsize(fmt)
        self._align(size)
        value: float | int = struct.unpack("<" + fmt, self._take(size))[0]
        return value

    def string(self) -> str:
        n = int(self.prim("I"))
        if n == 0 or n > MAX_STRING:
            raise CdrError(f"string length {n} out of range")
        raw = bytes(self._take(n))
        if raw[-1:] != b"\x00":
            raise CdrError("string is not NUL-terminated")
        try:
            return raw[:-1].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise CdrError(f"string is not UTF-8: {exc}") from None

    def bytes_seq(self) -> bytes:
        return bytes(self.bytes_view())

    def bytes_view(self) -> memoryview:
        """A byte sequence as a view into the payload (no copy: image pixels stay where they are)."""
        n = int(self.prim("I"))
        if n > MAX_SEQUENCE_BYTES:
            raise CdrError(f"sequence of {n} bytes is too large")
        return self._take(n)

    def f64_array(self, fixed: int | None = None) -> np.ndarray:
        n = int(self.prim("I")) if fixed is None else fixed
        if n > MAX_SEQUENCE_BYTES // 8:
            raise CdrError(f"sequence of {n} doubles is too large")
        if n:
            self._align(8)
        return np.frombuffer(bytes(self._take(8 * n)), dtype="<f8").astype(np.float64)


# ---------------------------------------------------------------------------------------------
# Messages


@dataclass
class Header:
    """std_msgs/msg/Header: a stamp (builtin_interfaces/Time) and a frame id."""

    sec: int = 0
    nanosec: int = 0
    frame_id: str = ""

    @property
    def stamp_ns(self) -> int:
        return self.sec * 1_000_000_000 + self.nanosec

    @classmethod
    def from_ns(cls, stamp_ns: int, frame_id: str = "") -> "Header":
        return cls(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000, frame_id)

    def write(self, w: CdrWriter) -> None:
        w.prim("i", self.sec)
        w.prim("I", self.nanosec)
        w.string(self.frame_id)

    @classmethod
    def read(cls, r: CdrReader) -> "Header":
        sec, nsec = int(r.prim("i")), int(r.prim("I"))
        if nsec >= 1_000_000_000:
            raise CdrError(f"nanosec {nsec} out of range")
        return cls(sec, nsec, r.string())


def encode_twist(linear: tuple[float, float, float], angular: tuple[float, float, float], header: Header | None = None) -> bytes:
    """geometry_msgs/msg/Twist, or TwistStamped when ``header`` is given."""
    w = CdrWriter()
    if header is not None:
        header.write(w)
    for v in (*linear, *angular):
        w.prim("d", float(v))
    return w.finish()


def decode_twist(payload: bytes, stamped: bool = False) -> tuple[Header | None, tuple[float, ...], tuple[float, ...]]:
    """Inverse of :func:`encode_twist`: (header or None, linear xyz, angular xyz)."""
    r = CdrReader(payload)
    header = Header.read(r) if stamped else None
    vals = tuple(float(r.prim("d")) for _ in range(6))
    return header, vals[:3], vals[3:]


@dataclass
class Image:
    """sensor_msgs/msg/Image (raw pixels)."""

    header: Header
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: bytes

    def encode(self) -> bytes:
        w = CdrWriter()
        self.header.write(w)
        w.prim("I", self.height)
        w.prim("I", self.width)
        w.string(self.encoding)
        w.prim("B", self.is_bigendian)
        w.prim("I", self.step)
        w.bytes_seq(self.data)
        return w.finish()

    @classmethod
    def decode(cls, payload: bytes) -> "Image":
        r = CdrReader(payload)
        header = Header.read(r)
        h, wd = int(r.prim("I")), int(r.prim("I"))
        enc = r.string()
        big, step = int(r.prim("B")), int(r.prim("I"))
        return cls(header, h, wd, enc, big, step, r.bytes_seq())


@dataclass
class CompressedImage:
    """sensor_msgs/msg/CompressedImage: ``format`` is e.g. ``"jpeg"`` or ``"rgb8; jpeg compressed bgr8"``."""

    header: Header
    format: str
    data: bytes

    def encode(self) -> bytes:
        w = CdrWriter()
        self.header.write(w)
        w.string(self.format)
        w.bytes_seq(self.data)
        return w.finish()

    @classmethod
    def decode(cls, payload: bytes) -> "CompressedImage":
        r = CdrReader(payload)
        return cls(Header.read(r), r.string(), r.bytes_seq())


@dataclass
class CameraInfo:
    """sensor_msgs/msg/CameraInfo, with the region of interest flattened into five fields."""

    header: Header
    height: int
    width: int
    distortion_model: str = "plumb_bob"
    d: np.ndarray = field(default_factory=lambda: np.zeros(5))
    k: np.ndarray = field(default_factory=lambda: np.zeros(9))
    r: np.ndarray = field(default_factory=lambda: np.eye(3).ravel())
    p: np.ndarray = field(default_factory=lambda: np.zeros(12))
    binning_x: int = 0
    binning_y: int = 0
    roi: tuple[int, int, int, int, bool] = (0, 0, 0, 0, False)

    def encode(self) -> bytes:
        w = CdrWriter()
        self.header.write(w)
        w.prim("I", self.height)
        w.prim("I", self.width)
        w.string(self.distortion_model)
        w.f64_array(self.d)
        w.f64_array(self.k, 9)
        w.f64_array(self.r, 9)
        w.f64_array(self.p, 12)
        w.prim("I", self.binning_x)
        w.prim("I", self.binning_y)
        for v in self.roi[:4]:
            w.prim("I", v)
        w.prim("B", int(bool(self.roi[4])))
        return w.finish()

    @classmethod
    def decode(cls, payload: bytes) -> "CameraInfo":
        r = CdrReader(payload)
        header = Header.read(r)
        h, wd = int(r.prim("I")), int(r.prim("I"))
        model = r.string()
        d, k, rr, p = r.f64_array(), r.f64_array(9), r.f64_array(9), r.f64_array(12)
        bx, by = int(r.prim("I")), int(r.prim("I"))
        roi = (int(r.prim("I")), int(r.prim("I")), int(r.prim("I")), int(r.prim("I")), bool(r.prim("B")))
        return cls(header, h, wd, model, d, k, rr, p, bx, by, roi)
