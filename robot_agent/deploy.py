"""Model deployment, agent side: the chunked push protocol, checksum checks, the local model store.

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


# ---------------------------------------------------------------------------------------------
# The local model store


@dataclass
class InstalledModel:
    """A verified model in the store: ``<root>/models/<sha256>/<filename>`` plus its card."""

    sha256: str
    name: str
    path: str
    card: dict[str, Any]
    installed_at: float

    def to_dict(self) -> dict[str, Any]:
        return {"sha256": self.sha256, "name": self.name, "path": self.path, "installed_at": self.installed_at,
                "arch": self.card.get("arch"), "run": self.card.get("run")}


class ModelStore:
    """Verified models on the robot, and which one is current (survives agent restarts).

    Installing is a rename of an already verified file into ``models/<sha256>/``; ``current.json``
    is replaced atomically, so a crash mid-install never leaves a half-written current model.
    """

    def __init__(self, root: str | Any) -> None:
        from pathlib import Path

        self.root = Path(root)
        self.models = self.root / "models"
        self.tmp = self.root / "tmp"
        for p in (self.models, self.tmp):
            p.mkdir(parents=True, exist_ok=True)

    def _meta(self, sha: str) -> InstalledModel | None:
        meta = self.models / sha / "meta.json"
        try:
            d = json.loads(meta.read_text())
            return InstalledModel(d["sha256"], d["name"], str(self.models / sha / d["filename"]), d.get("card", {}),
                                  d["installed_at"])
        except (OSError, KeyError, ValueError):
            return None

    def install(self, part: Any, sha256_hex: str, name: str, filename: str, card: dict[str, Any]) -> InstalledModel:
        """Move a verified file into the store (the caller checked ``sha256_hex``)."""
        import os
        import time

        folder = self.models / sha256_hex
        folder.mkdir(parents=True, exist_ok=True)
        os.replace(part, folder / filename)
        meta = {"sha256": sha256_hex, "name": name, "filename": filename, "card": card, "installed_at": time.time()}
        _atomic_write(folder / "meta.json", json.dumps(meta))
        if card:
            _atomic_write(folder / "model_card.json", json.dumps(card))
        m = self._meta(sha256_hex)
        assert m is not None
        return m

    def get(self, sha256_hex: str) -> InstalledModel | None:
        return self._meta(sha256_hex)

    def list(self) -> list[InstalledModel]:
        found = [self._meta(p.name) for p in self.models.iterdir() if p.is_dir()]
        return sorted((m for m in found if m is not None), key=lambda m: m.installed_at)

    def current(self) -> InstalledModel | None:
        try:
            sha = json.loads((self.root / "current.json").read_text())["sha256"]
        except (OSError, KeyError, ValueError):
            return None
        return self._meta(sha)

    def set_current(self, sha256_hex: str) -> None:
        _atomic_write(self.root / "current.json", json.dumps({"sha256": sha256_hex}))


def _atomic_write(path: Any, text: str) -> None:
    import os

    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# The agent's deploy service


@dataclass
class _Transfer:
    begin: Begin
    part: Any  # Path of the partial file
    received: bytearray  # one flag per chunk
    last_activity: float
    existing: InstalledModel | None = None  # the store already has this file
    n_received: int = 0


class DeployService:
    """Serves ``steerlab/<robot_id>/deploy``: receives, verifies and installs pushed models.

    Queries are handed from Zenoh's callback to a queue and handled on a thread of its own, so
    hashing and loading a large model never holds up a Zenoh thread. ``activate(model)`` loads
    an installed model and makes it drive (the agent's ``set_autopilot``); if it raises, the
    reply is ``load_failed`` and the current model is unchanged.
    """

    def __init__(self, robot_id: str, zenoh: Any, store: ModelStore, activate: Any = None, *,
                 max_bytes: int = MAX_MODEL_BYTES, idle_timeout_s: float = 60.0) -> None:
        self.key = deploy_key(robot_id)
        self.zenoh = zenoh
        self.store = store
        self.activate = activate
        self.max_bytes = max_bytes
        self.idle_timeout_s = idle_timeout_s
        self._transfer: _Transfer | None = None
        self._session: Any = None
        self._own_session = False
        self._queryable: Any = None
        self._queue: Any = None
        self._thread: Any = None
        self.counters = {"requests": 0, "decode_errors": 0, "chunk_checksum": 0, "checksum_mismatch": 0,
                         "installed": 0, "load_failed": 0}

    def start(self) -> None:
        import queue
        import threading

        if hasattr(self.zenoh, "declare_queryable"):
            self._session = self.zenoh
        else:
            self._session, self._own_session = self.zenoh.open(), True
        self._queue = queue.Queue()
        self._queryable = self._session.declare_queryable(self.key, self._queue.put)
        self._thread = threading.Thread(target=self._work, name="deploy", daemon=True)
        self._thread.start()

    def close(self) -> None:
        if self._queryable is not None:
            try:
                self._queryable.undeclare()
            except Exception:  # noqa: BLE001 - best effort at shutdown
                pass
            self._queryable = None
        if self._queue is not None:
            self._queue.put(None)
            self._thread.join(timeout=30)
            self._queue = None
        self._drop_transfer()
        if self._own_session and self._session is not None:
            self._session.close()
        self._session = None

    def _work(self) -> None:
        import logging

        log = logging.getLogger("steerlab.deploy")
        while True:
            query = self._queue.get()
            if query is None:
                return
            try:
                reply = self.handle(query.payload.to_bytes() if query.payload is not None else b"")
                query.reply(query.key_expr, reply.encode())
            except Exception:  # noqa: BLE001 - a bad request must not end the service
                log.exception("deploy request failed")
                try:
                    query.reply(query.key_expr, Reply(Code.INTERNAL, {"message": "internal error"}).encode())
                except Exception:  # noqa: BLE001
                    pass
            finally:
                query.drop()

    def handle(self, payload: bytes) -> Reply:
        """Decode and answer one request (public so tests can drive it without Zenoh)."""
        from robot_agent.protocol import ProtocolError

        self.counters["requests"] += 1
        try:
            req = decode_request(payload)
        except ProtocolError as exc:
            self.counters["decode_errors"] += 1
            return Reply(Code.BAD_REQUEST, {"message": f"{type(exc).__name__}: {exc}"})
        if isinstance(req, StatusQuery):
            return Reply(Code.OK, self.status())
        if isinstance(req, Begin):
            return self._begin(req)
        t = self._transfer
        if t is None or t.begin.transfer_id != req.transfer_id:
            return Reply(Code.UNKNOWN_TRANSFER, {"message": "no such transfer open"})
        import time

        t.last_activity = time.monotonic()
        if isinstance(req, Chunk):
            return self._chunk(t, req)
        if isinstance(req, Abort):
            self._drop_transfer()
            return Reply(Code.OK, {"aborted": True})
        return self._commit(t, req)

    def _begin(self, b: Begin) -> Reply:
        import shutil
        import time

        t = self._transfer
        if t is not None and t.begin.transfer_id == b.transfer_id:
            return Reply(Code.OK, self._progress(t))
        if t is not None and time.monotonic() - t.last_activity < self.idle_timeout_s:
            return Reply(Code.BUSY, {"message": f"transfer of {t.begin.name!r} in progress"})
        self._drop_transfer()
        existing = self.store.get(b.sha256.hex())
        if existing is None:
            free = shutil.disk_usage(self.store.tmp).free
            if b.size > self.max_bytes or b.size + (64 << 20) > free:
                return Reply(Code.TOO_LARGE, {"message": f"{b.size} bytes; limit {self.max_bytes}, free {free}"})
        part = self.store.tmp / f"{b.transfer_id.hex()}.part"
        if existing is None:
            with open(part, "wb") as f:
                f.truncate(b.size)
        t = _Transfer(b, part, bytearray(b.total), time.monotonic(), existing)
        self._transfer = t
        return Reply(Code.OK, self._progress(t))

    def _chunk(self, t: _Transfer, c: Chunk) -> Reply:
        b = t.begin
        if t.existing is not None:
            return Reply(Code.OK, self._progress(t))
        if c.total != b.total or c.index >= b.total:
            return Reply(Code.OUT_OF_RANGE, {"message": f"chunk {c.index}/{c.total} of a {b.total}-chunk transfer"})
        expected = min(b.chunk_size, b.size - c.index * b.chunk_size)
        if len(c.data) != expected:
            return Reply(Code.OUT_OF_RANGE, {"message": f"chunk {c.index} has {len(c.data)} bytes, expected {expected}"})
        if sha256_bytes(c.data) != c.sha256:
            self.counters["chunk_checksum"] += 1
            return Reply(Code.CHUNK_CHECKSUM, {"index": c.index, "message": "chunk checksum mismatch: resend"})
        with open(t.part, "r+b") as f:
            f.seek(c.index * b.chunk_size)
            f.write(c.data)
        if not t.received[c.index]:
            t.received[c.index] = 1
            t.n_received += 1
        return Reply(Code.OK, self._progress(t))

    def _commit(self, t: _Transfer, c: Commit) -> Reply:
        b = t.begin
        model = t.existing
        if model is None:
            if t.n_received < b.total:
                missing = [i for i, got in enumerate(t.received) if not got][:16]
                return Reply(Code.INCOMPLETE, {"missing": missing, **self._progress(t)})
            got = _file_sha256(t.part)
            if got != b.sha256.hex():
                self.counters["checksum_mismatch"] += 1
                self._drop_transfer()
                return Reply(Code.CHECKSUM_MISMATCH, {"expected": b.sha256.hex(), "got": got,
                                                      "message": "file checksum mismatch: rejected, model in use kept"})
            model = self.store.install(t.part, got, b.name, b.filename, b.card)
            self.counters["installed"] += 1
        self._transfer = None
        if c.activate:
            if self.activate is not None:
                try:
                    self.activate(model)
                except Exception as exc:  # noqa: BLE001 - reported to the server, old model kept
                    self.counters["load_failed"] += 1
                    return Reply(Code.LOAD_FAILED, {"message": f"{type(exc).__name__}: {exc}", "model": model.to_dict()})
            self.store.set_current(model.sha256)
        return Reply(Code.OK, {"model": model.to_dict(), "active": bool(c.activate)})

    def _progress(self, t: _Transfer) -> dict[str, Any]:
        b = t.begin
        return {"transfer": b.transfer_id.hex(), "received": t.n_received, "total": b.total,
                "already_installed": t.existing is not None}

    def _drop_transfer(self) -> None:
        t, self._transfer = self._transfer, None
        if t is not None and t.existing is None:
            try:
                t.part.unlink()
            except FileNotFoundError:
                pass

    def status(self) -> dict[str, Any]:
        cur = self.store.current()
        return {"current": None if cur is None else cur.to_dict(), "models": [m.to_dict() for m in self.store.list()],
                "transfer": None if self._transfer is None else self._progress(self._transfer),
                "deploy_version": DEPLOY_VERSION, "counters": dict(self.counters)}


def _file_sha256(path: Any) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()
