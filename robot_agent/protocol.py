"""The steerlab wire protocol: the Zenoh key expressions and messages of driving and streaming.

The traffic between the server and a robot agent goes through this module, so that a name or a
byte layout is defined in exactly one place; model deployment's key and messages are in
``robot_agent/model_wire.py``. See ``docs/architecture.md`` for the
byte-level description.

Every message starts with a 5-byte header: the magic ``b"STL"``, the protocol version
(u8) and the message type (u8). Numbers are little-endian. Decoders raise a subclass of
:class:`ProtocolError` for anything malformed, truncated, oversized or of a foreign
version; they never raise anything else on bad bytes.
"""

from __future__ import annotations

import enum
import json
import math
import re
import struct
from dataclasses import asdict, dataclass, field
from collections.abc import Callable
from typing import Any

PROTOCOL_VERSION = 1
MAGIC = b"STL"
_HEADER = struct.Struct("<3sBB")

KEY_PREFIX = "steerlab"
ROBOT_ID_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")

MAX_COMMAND_BYTES = 256
MAX_FRAMESET_BYTES = 8 * 1024 * 1024
MAX_IMAGE_BYTES = 4 * 1024 * 1024
MAX_STATE_BYTES = 64 * 1024
MAX_SENDER_BYTES = 64


class ProtocolError(ValueError):
    """Base class of every decoding failure."""


class TruncatedMessage(ProtocolError):
    """The payload ended before the message did."""


class BadMagic(ProtocolError):
    """The payload does not start with the steerlab magic: not one of ours."""


class UnsupportedVersion(ProtocolError):
    """The payload is from another protocol version."""


class WrongMessageType(ProtocolError):
    """A valid header, but for another kind of message than the one expected."""


class OversizedMessage(ProtocolError):
    """The payload, or a field inside it, is larger than the protocol allows."""


class MalformedField(ProtocolError):
    """A field holds a value outside its domain (NaN velocity, unknown mode, bad UTF-8...)."""


class MsgType(enum.IntEnum):
    COMMAND = 1
    FRAMESET = 2
    STATE = 3


class Mode(enum.IntEnum):
    """Who is driving. STOP is an explicit halt that the agent obeys at once."""

    STOP = 0
    TELEOP = 1
    AUTOPILOT = 2


# ---------------------------------------------------------------------------------------------
# Key expressions


def validate_robot_id(robot_id: str) -> str:
    """Return ``robot_id`` if it is a safe single key chunk, else raise ValueError."""
    if not ROBOT_ID_RE.match(robot_id):
        raise ValueError(f"robot id {robot_id!r} must match {ROBOT_ID_RE.pattern}")
    return robot_id


@dataclass(frozen=True)
class Keys:
    """The key expressions of one robot, all under ``steerlab/<robot_id>/``."""

    robot_id: str

    def __post_init__(self) -> None:
        validate_robot_id(self.robot_id)

    @property
    def base(self) -> str:
        return f"{KEY_PREFIX}/{self.robot_id}"

    @property
    def cmd(self) -> str:
        """Server to agent: :class:`Command` messages."""
        return f"{self.base}/cmd"

    @property
    def frames(self) -> str:
        """Agent to server: :class:`Frameset` messages, one per capture."""
        return f"{self.base}/frames"

    @property
    def state(self) -> str:
        """Agent to server: :class:`State` messages, 10 Hz or more."""
        return f"{self.base}/state"

    @property
    def alive(self) -> str:
        """Liveliness token the agent declares while it runs."""
        return f"{self.base}/alive"


ALL_ALIVE = f"{KEY_PREFIX}/*/alive"
ALL_STATE = f"{KEY_PREFIX}/*/state"
ALL_FRAMES = f"{KEY_PREFIX}/*/frames"


def robot_id_from_key(key: str) -> str:
    """Extract the robot id from any steerlab key expression, or raise ValueError."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != KEY_PREFIX:
        raise ValueError(f"not a steerlab key: {key!r}")
    return validate_robot_id(parts[1])


# ---------------------------------------------------------------------------------------------
# Header


def _pack_header(kind: MsgType) -> bytes:
    return _HEADER.pack(MAGIC, PROTOCOL_VERSION, int(kind))


def peek_type(payload: bytes) -> MsgType:
    """Validate the header and return the message type."""
    if len(payload) < _HEADER.size:
        raise TruncatedMessage(f"{len(payload)} bytes is shorter than the {_HEADER.size}-byte header")
    magic, version, kind = _HEADER.unpack_from(payload, 0)
    if magic != MAGIC:
        raise BadMagic(f"bad magic {magic!r}")
    if version != PROTOCOL_VERSION:
        raise UnsupportedVersion(f"protocol version {version}, this build speaks {PROTOCOL_VERSION}")
    try:
        return MsgType(kind)
    except ValueError:
        raise WrongMessageType(f"unknown message type {kind}") from None


def _expect(payload: bytes, kind: MsgType, limit: int) -> memoryview:
    if len(payload) > limit:
        raise OversizedMessage(f"{kind.name.lower()} of {len(payload)} bytes exceeds {limit}")
    got = peek_type(payload)
    if got != kind:
        raise WrongMessageType(f"expected {kind.name}, got {got.name}")
    return memoryview(payload)[_HEADER.size :]


class _Reader:
    """Bounds-checked sequential reader over a memoryview."""

    def __init__(self, buf: memoryview) -> None:
        self.buf = buf
        self.pos = 0

    def unpack(self, st: struct.Struct) -> tuple[Any, ...]:
        if self.pos + st.size > len(self.buf):
            raise TruncatedMessage(f"needed {st.size} bytes at offset {self.pos}, have {len(self.buf) - self.pos}")
        out = st.unpack_from(self.buf, self.pos)
        self.pos += st.size
        return out

    def blob(self, limit: int, what: str) -> bytes:
        (n,) = self.unpack(_U32)
        if n > limit:
            raise OversizedMessage(f"{what} of {n} bytes exceeds {limit}")
        if self.pos + n > len(self.buf):
            raise TruncatedMessage(f"{what} claims {n} bytes, {len(self.buf) - self.pos} remain")
        out = bytes(self.buf[self.pos : self.pos + n])
        self.pos += n
        return out

    def text(self, limit: int, what: str) -> str:
        (n,) = self.unpack(_U8)
        if n > limit:
            raise OversizedMessage(f"{what} of {n} bytes exceeds {limit}")
        if self.pos + n > len(self.buf):
            raise TruncatedMessage(f"{what} claims {n} bytes, {len(self.buf) - self.pos} remain")
        raw = bytes(self.buf[self.pos : self.pos + n])
        self.pos += n
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise MalformedField(f"{what} is not UTF-8: {exc}") from None

    def take(self, n: int, what: str) -> bytes:
        if self.pos + n > len(self.buf):
            raise TruncatedMessage(f"{what} claims {n} bytes, {len(self.buf) - self.pos} remain")
        out = bytes(self.buf[self.pos : self.pos + n])
        self.pos += n
        return out

    def done(self) -> bool:
        return self.pos >= len(self.buf)

    def end(self) -> None:
        if self.pos != len(self.buf):
            raise MalformedField(f"{len(self.buf) - self.pos} trailing bytes")


_U8 = struct.Struct("<B")
_U32 = struct.Struct("<I")


def _finite(value: float, what: str) -> float:
    if not math.isfinite(value):
        raise MalformedField(f"{what} is not finite: {value}")
    return value


def _mode(value: int) -> Mode:
    try:
        return Mode(value)
    except ValueError:
        raise MalformedField(f"unknown mode {value}") from None


def _sender_bytes(sender: str) -> bytes:
    raw = sender.encode("utf-8")
    if len(raw) > MAX_SENDER_BYTES:
        raise ValueError(f"sender name of {len(raw)} bytes exceeds {MAX_SENDER_BYTES}")
    return raw


# ---------------------------------------------------------------------------------------------
# Command


_COMMAND = struct.Struct("<QqddB")


@dataclass(frozen=True)
class Command:
    """A velocity command from a sender (the server, an expert, an autopilot).

    ``seq`` increases by one per message from a sender; ``stamp_ns`` is the sender's wall
    clock at sending. The agent quantizes and clamps ``linear``/``angular`` itself.
    """

    seq: int
    stamp_ns: int
    linear: float
    angular: float
    mode: Mode
    sender: str

    def encode(self) -> bytes:
        sender = _sender_bytes(self.sender)
        return b"".join(
            (
                _pack_header(MsgType.COMMAND),
                _COMMAND.pack(self.seq, self.stamp_ns, self.linear, self.angular, int(self.mode)),
                _U8.pack(len(sender)),
                sender,
            )
        )

    @classmethod
    def decode(cls, payload: bytes) -> "Command":
        r = _Reader(_expect(payload, MsgType.COMMAND, MAX_COMMAND_BYTES))
        seq, stamp_ns, linear, angular, mode = r.unpack(_COMMAND)
        sender = r.text(MAX_SENDER_BYTES, "sender")
        r.end()
        return cls(seq, stamp_ns, _finite(linear, "linear"), _finite(angular, "angular"), _mode(mode), sender)


# ---------------------------------------------------------------------------------------------
# Frameset


_INTRINSICS = struct.Struct("<HHddddd")
_APPLIED = struct.Struct("<QddB")
_FRAME_HEAD = struct.Struct("<QQ")
_EXT_HEAD = struct.Struct("<BH")
_F64 = struct.Struct("<d")
EXT_EXPERT = 1
"""Frameset extension tag: the sim expert's angular velocity (rad/s, f64) for this capture."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of color and (aligned) depth. ``depth_scale`` is metres per unit."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float = 0.001

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class AppliedCommand:
    """The command the agent was applying at a capture: the training label."""

    seq: int
    linear: float
    angular: float
    mode: Mode

    def to_dict(self) -> dict[str, Any]:
        return {"seq": self.seq, "linear": self.linear, "angular": self.angular, "mode": self.mode.name.lower()}


@dataclass(frozen=True)
class Frameset:
    """One capture: JPEG color, lossless 16-bit PNG depth (mm, 0 = invalid), and its label."""

    seq: int
    capture_ns: int
    intrinsics: Intrinsics
    applied: AppliedCommand
    color_jpeg: bytes
    depth_png: bytes
    expert_angular: float | None = None
    """What the sim expert would command for this capture (rad/s), whoever drives; None if no expert."""

    def encode(self) -> bytes:
        i, a = self.intrinsics, self.applied
        if len(self.color_jpeg) > MAX_IMAGE_BYTES or len(self.depth_png) > MAX_IMAGE_BYTES:
            raise ValueError("image exceeds MAX_IMAGE_BYTES")
        ext = b""
        if self.expert_angular is not None:
            ext = _EXT_HEAD.pack(EXT_EXPERT, _F64.size) + _F64.pack(float(self.expert_angular))
        return b"".join(
            (
                _pack_header(MsgType.FRAMESET),
                _FRAME_HEAD.pack(self.seq, self.capture_ns),
                _INTRINSICS.pack(i.width, i.height, i.fx, i.fy, i.cx, i.cy, i.depth_scale),
                _APPLIED.pack(a.seq, a.linear, a.angular, int(a.mode)),
                _U32.pack(len(self.color_jpeg)),
                self.color_jpeg,
                _U32.pack(len(self.depth_png)),
                self.depth_png,
                ext,
            )
        )

    @classmethod
    def decode(cls, payload: bytes) -> "Frameset":
        r = _Reader(_expect(payload, MsgType.FRAMESET, MAX_FRAMESET_BYTES))
        seq, capture_ns = r.unpack(_FRAME_HEAD)
        w, h, fx, fy, cx, cy, scale = r.unpack(_INTRINSICS)
        if not (0 < w <= 4096 and 0 < h <= 4096):
            raise MalformedField(f"image size {w}x{h} out of range")
        for name, v in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy), ("depth_scale", scale)):
            _finite(v, name)
        aseq, lin, ang, mode = r.unpack(_APPLIED)
        applied = AppliedCommand(aseq, _finite(lin, "linear"), _finite(ang, "angular"), _mode(mode))
        color = r.blob(MAX_IMAGE_BYTES, "color")
        depth = r.blob(MAX_IMAGE_BYTES, "depth")
        expert = None
        while not r.done():  # optional extensions: (tag u8, length u16, bytes); unknown tags are skipped
            tag, n = r.unpack(_EXT_HEAD)
            body = r.take(n, "extension")
            if tag == EXT_EXPERT:
                if n != _F64.size:
                    raise MalformedField(f"expert extension of {n} bytes, expected {_F64.size}")
                expert = _finite(_F64.unpack(body)[0], "expert_angular")
        return cls(seq, capture_ns, Intrinsics(w, h, fx, fy, cx, cy, scale), applied, color, depth, expert)


# ---------------------------------------------------------------------------------------------
# State


@dataclass
class State:
    """The agent's health and situation, published at 10 Hz or more as UTF-8 JSON.

    ``stop_reason`` is None while the robot may move, else why it is stopped:
    ``"no_command"``, ``"cmd_timeout"``, ``"stop_command"``, ``"no_model"`` (autopilot mode
    asked for with no model loaded), ``"shutdown"``.
    """

    robot_id: str
    stamp_ns: int
    mode: str
    applied: dict[str, Any]
    pose: list[float] | None = None
    collisions: int = 0
    in_collision: bool = False
    watchdog_ok: bool = False
    stop_reason: str | None = "no_command"
    fps: float = 0.0
    frames_sent: int = 0
    frames_dropped: int = 0
    decode_errors: int = 0
    commands_rejected: int = 0
    last_cmd_latency_ms: float | None = None
    world: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    _REQUIRED = {"robot_id": str, "stamp_ns": int, "mode": str, "applied": dict}

    def encode(self) -> bytes:
        body = json.dumps(asdict(self), separators=(",", ":"), allow_nan=False).encode("utf-8")
        out = _pack_header(MsgType.STATE) + body
        if len(out) > MAX_STATE_BYTES:
            raise ValueError(f"state of {len(out)} bytes exceeds {MAX_STATE_BYTES}")
        return out

    @classmethod
    def decode(cls, payload: bytes) -> "State":
        body = _expect(payload, MsgType.STATE, MAX_STATE_BYTES)
        try:
            data = json.loads(bytes(body).decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            raise MalformedField(f"state is not JSON: {exc}") from None
        if not isinstance(data, dict):
            raise MalformedField("state must be a JSON object")
        for name, typ in cls._REQUIRED.items():
            if not isinstance(data.get(name), typ) or (typ is int and isinstance(data.get(name), bool)):
                raise MalformedField(f"state field {name!r} missing or not {typ.__name__}")
        known = {f for f in cls.__dataclass_fields__ if not f.startswith("_")}
        try:
            return cls(**{k: v for k, v in data.items() if k in known})
        except TypeError as exc:
            raise MalformedField(str(exc)) from None


def decode_any(payload: bytes) -> Command | Frameset | State:
    """Decode whichever steerlab message ``payload`` holds."""
    decoders: dict[MsgType, Callable[[bytes], Command | Frameset | State]] = {
        MsgType.COMMAND: Command.decode, MsgType.FRAMESET: Frameset.decode, MsgType.STATE: State.decode}
    return decoders[peek_type(payload)](payload)
