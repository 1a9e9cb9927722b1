"""Model deployment, agent side: the queryable that receives, verifies and installs pushed models.

The protocol (messages, byte layout, decoding) is :mod:`robot_agent.model_wire`, the store
of verified models :mod:`robot_agent.model_store`. A push is BEGIN, CHUNK x total, COMMIT,
one query each, each answered by one :class:`~robot_agent.model_wire.Reply`; see docs/deploy.md.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, replace
from typing import Any

from robot_agent.model_wire import (
    DEPLOY_VERSION,
    MAX_MODEL_BYTES,
    Abort,
    Begin,
    Chunk,
    Code,
    Commit,
    Reply,
    StatusQuery,
    decode_request,
    deploy_key,
    sha256_bytes,
)
from robot_agent.model_store import InstalledModel, ModelStore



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
        relabel = bool(b.card) and (model.name, model.card) != (b.name, b.card)
        if relabel:  # the same file pushed as another variant: a new name and card, kept once it loads
            model = replace(model, name=b.name, card=b.card)
        self._transfer = None
        if c.activate:
            if self.activate is not None:
                try:
                    self.activate(model)
                except Exception as exc:  # noqa: BLE001 - reported to the server, old model kept
                    self.counters["load_failed"] += 1
                    return Reply(Code.LOAD_FAILED, {"message": f"{type(exc).__name__}: {exc}", "model": model.to_dict()})
        if relabel:
            model = self.store.relabel(model.sha256, b.name, b.card)
        if c.activate:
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
