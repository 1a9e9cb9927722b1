"""The model push protocol: its messages, their byte layout and decoding (agent and server share it).

The server pushes an exported model to ``steerlab/<robot_id>/deploy``, a Zenoh queryable on the
agent. Every request is one query whose payload is a deploy message, and every query gets one
:class:`Reply`; the server sends the next request only after the previous one was acknowledged,
so a 340 MB model never floods a Wi-Fi link. A push is BEGIN (size, chunk size, SHA-256 of the
whole file, name, model card), CHUNK x total (index, total, SHA-256 of the chunk, bytes),
COMMIT (verify the whole file, install, optionally activate). A chunk whose bytes do not match its
checksum is refused (``chunk_checksum``) and resent; a file whose SHA-256 differs from BEGIN's is
deleted (``checksum_mismatch``) and the model in use stays. The byte layout is in docs/deploy.md.

Messages have their own 5-byte header, magic ``b"STD"``, :data:`DEPLOY_VERSION` and a type, and
decode with the protocol's typed errors (:class:`~robot_agent.protocol.ProtocolError` subclasses).
"""

from __future__ import annotations

import enum
import hashlib
import json
import struct
from dataclasses import dataclass, field
from typing import Any

from robot_agent.protocol import (
    BadMagic,
    MalformedField,
    OversizedMessage,
    TruncatedMessage,
    UnsupportedVersion,
    WrongMessageType,
    validate_robot_id,
)

DEPLOY_VERSION = 1
DEPLOY_MAGIC = b"STD"
DEFAULT_CHUNK = 1 << 20
MAX_CHUNK = 8 << 20
MAX_CARD_BYTES = 256 << 10
MAX_MODEL_BYTES = 2 << 30
_HEADER = struct.Struct("<3sBB")
_U8, _U32 = struct.Struct("<B"), struct.Struct("<I")
_BEGIN = struct.Struct("<16sQII32s")
_CHUNK = struct.Struct("<16sII32s")
_COMMIT = struct.Struct("<16sB")
_ABORT = struct.Struct("<16s")


def deploy_key(robot_id: str) -> str:
    """The agent's deploy queryable: ``steerlab/<robot_id>/deploy``."""
    return f"steerlab/{validate_robot_id(robot_id)}/deploy"


class DeployMsg(enum.IntEnum):
    BEGIN = 1
    CHUNK = 2
    COMMIT = 3
    ABORT = 4
    STATUS = 5
    REPLY = 6


class Code(enum.IntEnum):
    """Reply status. Everything but OK leaves the installed and active model as they were."""

    OK = 0
    BAD_REQUEST = 1  # the request did not decode
    UNKNOWN_TRANSFER = 2  # no such transfer open (agent restarted, or aborted)
    CHUNK_CHECKSUM = 3  # the chunk's bytes do not match its SHA-256: resend it
    OUT_OF_RANGE = 4  # index/total/size inconsistent with BEGIN
    INCOMPLETE = 5  # COMMIT before every chunk arrived
    CHECKSUM_MISMATCH = 6  # the whole file's SHA-256 differs from BEGIN's: rejected, deleted
    LOAD_FAILED = 7  # installed file does not load as a model: not activated
    BUSY = 8  # another transfer is in progress
    TOO_LARGE = 9  # over the agent's size limit or its free disk
    INTERNAL = 10


def _header(kind: DeployMsg) -> bytes:
    return _HEADER.pack(DEPLOY_MAGIC, DEPLOY_VERSION, int(kind))


def _text(raw: str, what: str) -> bytes:
    b = raw.encode("utf-8")
    if len(b) > 255:
        raise ValueError(f"{what} of {len(b)} bytes exceeds 255")
    return _U8.pack(len(b)) + b


@dataclass(frozen=True)
class Begin:
    transfer_id: bytes  # 16 random bytes
    size: int
    chunk_size: int
    total: int
    sha256: bytes  # 32-byte digest of the whole file
    name: str
    filename: str  # "model.onnx" or "model.ts": decides the backend on the agent
    card: dict[str, Any] = field(default_factory=dict)

    def encode(self) -> bytes:
        card = json.dumps(self.card, separators=(",", ":")).encode("utf-8")
        return b"".join((_header(DeployMsg.BEGIN), _BEGIN.pack(self.transfer_id, self.size, self.chunk_size, self.total,
                         self.sha256), _text(self.name, "name"), _text(self.filename, "filename"), _U32.pack(len(card)), card))


@dataclass(frozen=True)
class Chunk:
    transfer_id: bytes
    index: int
    total: int
    sha256: bytes  # digest of ``data``
    data: bytes

    def encode(self) -> bytes:
        return b"".join((_header(DeployMsg.CHUNK), _CHUNK.pack(self.transfer_id, self.index, self.total, self.sha256),
                         _U32.pack(len(self.data)), self.data))


@dataclass(frozen=True)
class Commit:
    transfer_id: bytes
    activate: bool = True

    def encode(self) -> bytes:
        return _header(DeployMsg.COMMIT) + _COMMIT.pack(self.transfer_id, int(self.activate))


@dataclass(frozen=True)
class Abort:
    transfer_id: bytes

    def encode(self) -> bytes:
        return _header(DeployMsg.ABORT) + _ABORT.pack(self.transfer_id)


@dataclass(frozen=True)
class StatusQuery:
    def encode(self) -> bytes:
        return _header(DeployMsg.STATUS)


@dataclass(frozen=True)
class Reply:
    code: Code
    body: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.code == Code.OK

    def encode(self) -> bytes:
        body = json.dumps(self.body, separators=(",", ":"), allow_nan=False).encode("utf-8")
        return _header(DeployMsg.REPLY) + _U8.pack(int(self.code)) + _U32.pack(len(body)) + body

    @classmethod
    def decode(cls, payload: bytes) -> "Reply":
        kind, r = _open(payload)
        if kind != DeployMsg.REPLY:
            raise WrongMessageType(f"expected REPLY, got {kind.name}")
        (code,) = r.take(_U8)
        try:
            c = Code(code)
        except ValueError:
            raise MalformedField(f"unknown reply code {code}") from None
        try:
            body = json.loads(r.blob(MAX_CARD_BYTES, "reply body"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise MalformedField(f"reply body is not JSON: {exc}") from None
        r.end()
        if not isinstance(body, dict):
            raise MalformedField("reply body must be a JSON object")
        return cls(c, body)


Request = Begin | Chunk | Commit | Abort | StatusQuery


class _Reader:
    def __init__(self, buf: memoryview) -> None:
        self.buf, self.pos = buf, 0

    def take(self, st: struct.Struct) -> tuple[Any, ...]:
        if self.pos + st.size > len(self.buf):
            raise TruncatedMessage(f"needed {st.size} bytes at offset {self.pos}, have {len(self.buf) - self.pos}")
        out = st.unpack_from(self.buf, self.pos)
        self.pos += st.size
        return out

    def raw(self, n: int, what: str) -> bytes:
        if self.pos + n > len(self.buf):
            raise TruncatedMessage(f"{what} claims {n} bytes, {len(self.buf) - self.pos} remain")
        out = bytes(self.buf[self.pos : self.pos + n])
        self.pos += n
        return out

    def blob(self, limit: int, what: str) -> bytes:
        (n,) = self.take(_U32)
        if n > limit:
            raise OversizedMessage(f"{what} of {n} bytes exceeds {limit}")
        return self.raw(n, what)

    def text(self, what: str) -> str:
        (n,) = self.take(_U8)
        try:
            return self.raw(n, what).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise MalformedField(f"{what} is not UTF-8: {exc}") from None

    def end(self) -> None:
        if self.pos != len(self.buf):
            raise MalformedField(f"{len(self.buf) - self.pos} trailing bytes")


def _open(payload: bytes) -> tuple[DeployMsg, _Reader]:
    if len(payload) > MAX_CHUNK + 1024:
        raise OversizedMessage(f"deploy message of {len(payload)} bytes exceeds {MAX_CHUNK + 1024}")
    if len(payload) < _HEADER.size:
        raise TruncatedMessage(f"{len(payload)} bytes is shorter than the {_HEADER.size}-byte header")
    magic, version, kind = _HEADER.unpack_from(payload, 0)
    if magic != DEPLOY_MAGIC:
        raise BadMagic(f"bad magic {magic!r}: not a deploy message")
    if version != DEPLOY_VERSION:
        raise UnsupportedVersion(f"deploy protocol version {version}, this build speaks {DEPLOY_VERSION}")
    try:
        k = DeployMsg(kind)
    except ValueError:
        raise WrongMessageType(f"unknown deploy message type {kind}") from None
    return k, _Reader(memoryview(payload)[_HEADER.size :])


def decode_request(payload: bytes) -> Request:
    """Decode a request sent to the deploy queryable; raises ProtocolError subclasses only."""
    kind, r = _open(payload)
    out: Request
    if kind == DeployMsg.BEGIN:
        tid, size, chunk_size, total, digest = r.take(_BEGIN)
        name, filename = r.text("name"), r.text("filename")
        try:
            card = json.loads(r.blob(MAX_CARD_BYTES, "card") or b"{}")
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise MalformedField(f"card is not JSON: {exc}") from None
        if not isinstance(card, dict):
            raise MalformedField("card must be a JSON object")
        if not 0 < chunk_size <= MAX_CHUNK or size <= 0 or total != -(-size // chunk_size):
            raise MalformedField(f"inconsistent size {size}, chunk size {chunk_size}, total {total}")
        if filename not in ("model.onnx", "model.ts"):
            raise MalformedField(f"filename must be model.onnx or model.ts, not {filename!r}")
        out = Begin(tid, size, chunk_size, total, digest, name, filename, card)
    elif kind == DeployMsg.CHUNK:
        tid, index, total, digest = r.take(_CHUNK)
        out = Chunk(tid, index, total, digest, r.blob(MAX_CHUNK, "chunk"))
    elif kind == DeployMsg.COMMIT:
        tid, activate = r.take(_COMMIT)
        out = Commit(tid, bool(activate))
    elif kind == DeployMsg.ABORT:
        (tid,) = r.take(_ABORT)
        out = Abort(tid)
    elif kind == DeployMsg.STATUS:
        out = StatusQuery()
    else:
        raise WrongMessageType(f"{kind.name} is not a request")
    r.end()
    return out


def sha256_bytes(data: bytes) -> bytes:
    return hashlib.sha256(data).digest()
