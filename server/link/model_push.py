"""Model deployment, server side: push a run's exported model to an agent over Zenoh.

:func:`push_model` speaks the request/acknowledge protocol of :mod:`robot_agent.model_wire`
(BEGIN, CHUNK x n, COMMIT; one query per request, the next only after the ack). A chunk the
agent refuses as corrupted, or whose ack does not come in time, is resent up to ``retries``
times; any other refusal ends the push with :class:`DeployRejected`. :class:`DeployManager`
runs pushes on threads for the web UI and keeps their progress; :class:`server.services.Services`
owns it and closes it (cancelling pushes in flight) when the server stops.
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from robot_agent.model_wire import (
    DEFAULT_CHUNK,
    Abort,
    Begin,
    Chunk,
    Code,
    Commit,
    Reply,
    StatusQuery,
    deploy_key,
    sha256_bytes,
)
from robot_agent.protocol import ProtocolError

log = logging.getLogger(__name__)


class DeployError(RuntimeError):
    """The push failed: no agent answered, or the transfer broke."""


class DeployRejected(DeployError):
    """The agent answered with a refusal ``code`` (see :class:`robot_agent.model_wire.Code`)."""

    def __init__(self, code: Code, body: dict[str, Any]) -> None:
        self.code, self.body = code, body
        super().__init__(f"{code.name.lower()}: {body.get('message', body)}")


def request(session: Any, robot_id: str, payload: bytes, timeout_s: float) -> Reply:
    """One deploy query; the agent's decoded reply. Raises DeployError if none comes."""
    replies = list(session.get(deploy_key(robot_id), payload=payload, timeout=timeout_s))
    for r in replies:
        if r.ok is None:
            continue
        try:
            return Reply.decode(r.ok.payload.to_bytes())
        except ProtocolError as exc:
            raise DeployError(f"undecodable reply from {robot_id}: {exc}") from None
    raise DeployError(f"no deploy reply from {robot_id} within {timeout_s:g} s (agent gone, or deploy disabled)")


def agent_models(session: Any, robot_id: str, timeout_s: float = 3.0) -> dict[str, Any]:
    """The agent's model store: current model, installed models, an open transfer."""
    reply = request(session, robot_id, StatusQuery().encode(), timeout_s)
    if not reply.ok:
        raise DeployRejected(reply.code, reply.body)
    return reply.body


def push_model(session: Any, robot_id: str, path: str | Path, *, name: str, card: dict[str, Any] | None = None,
               chunk_size: int = DEFAULT_CHUNK, activate: bool = True, timeout_s: float = 10.0,
               commit_timeout_s: float = 120.0, retries: int = 3,
               progress: Callable[[int, int], None] | None = None,
               cancel: threading.Event | None = None) -> dict[str, Any]:
    """Push the model file at ``path`` to ``robot_id``; return the agent's COMMIT reply body.

    ``progress(sent_bytes, total_bytes)`` is called after each acknowledged chunk. The agent
    verifies each chunk's SHA-256 and the whole file's before installing; with ``activate``
    it loads the model and makes it the autopilot.
    """
    path = Path(path)
    size = path.stat().st_size
    total = -(-size // chunk_size)
    digest = _sha256_file(path)
    tid = os.urandom(16)
    # The agent knows two file names, one per backend; every ONNX precision variant is a "model.onnx" there.
    begin = Begin(tid, size, chunk_size, total, digest, name, "model.ts" if path.suffix == ".ts" else "model.onnx", card or {})
    reply = request(session, robot_id, begin.encode(), timeout_s)
    if not reply.ok:
        raise DeployRejected(reply.code, reply.body)
    try:
        if not reply.body.get("already_installed"):
            with open(path, "rb") as f:
                for index in range(total):
                    if cancel is not None and cancel.is_set():
                        raise DeployError("cancelled")
                    data = f.read(chunk_size)
                    _send_chunk(session, robot_id, Chunk(tid, index, total, sha256_bytes(data), data), timeout_s, retries)
                    if progress is not None:
                        progress(min(size, (index + 1) * chunk_size), size)
        elif progress is not None:
            progress(size, size)
        reply = request(session, robot_id, Commit(tid, activate).encode(), commit_timeout_s)
    except BaseException:
        try:
            request(session, robot_id, Abort(tid).encode(), timeout_s)
        except DeployError:
            pass
        raise
    if not reply.ok:
        raise DeployRejected(reply.code, reply.body)
    return reply.body


def _send_chunk(session: Any, robot_id: str, chunk: Chunk, timeout_s: float, retries: int) -> None:
    payload = chunk.encode()
    for attempt in range(retries + 1):
        try:
            reply = request(session, robot_id, payload, timeout_s)
        except DeployError:
            if attempt == retries:
                raise
            continue
        if reply.ok:
            return
        if reply.code != Code.CHUNK_CHECKSUM or attempt == retries:
            raise DeployRejected(reply.code, reply.body)
        log.warning("agent %s refused chunk %d (checksum): resending", robot_id, chunk.index)


def _sha256_file(path: Path) -> bytes:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.digest()


BACKEND_FILES = {"onnx": "model.onnx", "onnx-int8fc": "model_int8fc.onnx", "openvino-bf16": "model.onnx", "torchscript": "model.ts"}
BACKEND_VARIANT = {"onnx": "fp32", "onnx-int8fc": "int8-fc", "openvino-bf16": "openvino-bf16", "torchscript": "fp32"}
# What the agent is told of the variant; ``runtime`` and ``precision_hint`` choose how it runs the file
# (robot_agent.autopilot.card_runtime): openvino-bf16 is the fp32 model.onnx, run by OpenVINO in bf16.
VARIANT_FIELDS = ("precision", "runtime", "precision_hint", "inference_precision", "test_mae", "mae_delta_pct", "batch5_ms")


class NotDeployable(ValueError):
    """The export exists but its card says it may not drive (e.g. an int8 variant too far off fp32)."""


def export_of(run_dir: Path, backend: str = "onnx") -> tuple[Path, dict[str, Any]]:
    """The exported model file of a run for ``backend`` (see :data:`BACKEND_FILES`) and its slim card.

    ``onnx-int8fc`` is the int8 fully-connected variant, ``openvino-bf16`` the same ``model.onnx``
    as ``onnx`` with a card that has the agent run it on OpenVINO in bf16; each is refused
    (:class:`NotDeployable`) unless the model card measured its test MAE within 1 % of fp32.
    """
    if backend not in BACKEND_FILES:
        raise ValueError(f"backend must be one of {sorted(BACKEND_FILES)}, not {backend!r}")
    export = run_dir / "export"
    file = export / BACKEND_FILES[backend]
    if not file.exists():
        raise FileNotFoundError(f"run {run_dir.name} has no {file.name}; export it first")
    card_file = export / "model_card.json"
    card = json.loads(card_file.read_text()) if card_file.exists() else {}
    variant_name = BACKEND_VARIANT[backend]
    variant = (card.get("variants") or {}).get(variant_name)
    if variant_name != "fp32" and not (variant and variant.get("deployable")):
        why = (variant or {}).get("not_deployable_because", "its accuracy was not measured at export")
        raise NotDeployable(f"run {run_dir.name}'s {variant_name} model is not deployable: {why}")
    # Only the parts the robot shows; the card's normalization and configs stay on the server.
    slim = {k: card.get(k) for k in ("run", "arch", "params", "dataset", "metrics") if k in card}
    slim.setdefault("run", run_dir.name)
    slim["precision"] = variant_name
    if variant:
        slim["variant"] = {k: variant.get(k) for k in VARIANT_FIELDS if k in variant}
    return file, slim


@dataclass
class Push:
    """One push as the UI sees it."""

    id: int
    robot_id: str
    run_id: str
    backend: str
    state: str = "running"  # running | done | failed | cancelled
    sent: int = 0
    size: int = 0
    started_at: float = field(default_factory=time.time)
    finished_at: float | None = None
    error: str | None = None
    code: str | None = None
    result: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["fraction"] = (self.sent / self.size) if self.size else 0.0
        elapsed = (self.finished_at or time.time()) - self.started_at
        d["mb_per_s"] = round(self.sent / 1e6 / elapsed, 2) if elapsed > 0 else None
        return d


class DeployManager:
    """Pushes in progress and done, one thread each; at most one running push per robot."""

    def __init__(self, session_of: Callable[[], Any], runs_dir: Path, chunk_size: int = DEFAULT_CHUNK) -> None:
        self._session_of = session_of
        self.runs_dir = runs_dir
        self.chunk_size = chunk_size
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self.pushes: dict[int, Push] = {}
        self._cancel: dict[int, threading.Event] = {}
        self._threads: list[threading.Thread] = []

    def start(self, robot_id: str, run_id: str, backend: str = "onnx", activate: bool = True) -> Push:
        """Begin pushing ``run_id``'s export to ``robot_id`` in the background."""
        run_dir = (self.runs_dir / run_id).resolve()
        if run_dir.parent != self.runs_dir.resolve() or not run_dir.is_dir():
            raise FileNotFoundError(f"no run {run_id!r}")
        file, card = export_of(run_dir, backend)
        with self._lock:
            if any(p.robot_id == robot_id and p.state == "running" for p in self.pushes.values()):
                raise RuntimeError(f"a push to {robot_id} is already running")
            push = Push(next(self._ids), robot_id, run_id, backend, size=file.stat().st_size)
            self.pushes[push.id] = push
            cancel = self._cancel[push.id] = threading.Event()
        name = f"{card.get('arch', 'model')}:{run_id}" + ("" if card["precision"] == "fp32" else f":{card['precision']}")

        def run() -> None:
            def progress(sent: int, size: int) -> None:
                push.sent, push.size = sent, size

            try:
                push.result = push_model(self._session_of(), robot_id, file, name=name, card=card, activate=activate,
                                         chunk_size=self.chunk_size, progress=progress, cancel=cancel)
                push.state = "done"
            except DeployRejected as exc:
                push.state, push.error, push.code = "failed", str(exc), exc.code.name.lower()
            except Exception as exc:  # noqa: BLE001 - reported to the UI
                push.state, push.error = ("cancelled" if cancel.is_set() else "failed"), str(exc)
            finally:
                push.finished_at = time.time()

        thread = threading.Thread(target=run, name=f"deploy-{robot_id}", daemon=True)
        with self._lock:
            self._threads = [th for th in self._threads if th.is_alive()] + [thread]
        thread.start()
        return push

    def cancel(self, push_id: int) -> bool:
        ev = self._cancel.get(push_id)
        if ev is None:
            return False
        ev.set()
        return True

    def close(self, timeout: float = 10.0) -> None:
        """Cancel every push and wait (bounded) for their threads: a push ends at its next chunk."""
        with self._lock:
            events, threads = list(self._cancel.values()), list(self._threads)
        for ev in events:
            ev.set()
        deadline = time.monotonic() + timeout
        for th in threads:
            th.join(max(0.0, deadline - time.monotonic()))

    def list(self, robot_id: str | None = None) -> list[dict[str, Any]]:
        with self._lock:
            items = [p for p in self.pushes.values() if robot_id is None or p.robot_id == robot_id]
        return [p.to_dict() for p in sorted(items, key=lambda p: -p.id)]
