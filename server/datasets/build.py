"""Build a dataset from sessions: apply their edits, decode every frame into memory-mapped arrays.

The build is a pure function of its :class:`BuildConfig` and the recordings: the config names
the sessions and pins the edits applied (taken from the catalog at build time, or from a card
when rebuilding), so the same config gives the same content hash. Work happens in
``<data>/tmp/<id>.building/``, renamed to ``<data>/datasets/<id>/`` only when every file is
complete and synced; the catalog row is written after the rename. Nothing is half-written.

Speed: rows are decoded in blocks of :data:`BLOCK_ROWS` by a pool of ``workers``: processes forked
from this one where that is safe (see :class:`_Pool`; the build job's own process), else threads.
Processes do not share the GIL (about a tenth of a frame's CPU holds it); on a loaded machine
both cost the same CPU per frame. One block reads and decompresses the chunks it needs once, into the worker's reused
buffers; then each color frame is decoded with OpenCV straight to RGB, hashed, counted (training
rows, exact integer statistics) and written into the ``.npy`` file while it is in cache, and the
depth frames likewise, straight from the decompressed chunks (see :func:`_decode_block`).
"""

from __future__ import annotations

import errno
import hashlib
import json
import multiprocessing
import os
import secrets
import shutil
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from server.catalog import datasets as D
from server.catalog import edits as E
from server.curate import edit_rules as ed
from server.curate.frames import MODES, FrameReader
from server.curate.labels import check_shift, shift_labels
from server.curate.library import Library
from server.datasets import card as C
from server.datasets.split import StatsAccumulator, make_split
from server.durable import fsync_dir

BLOCK_ROWS = 128
FLUSH_BLOCKS = 4
"""The build flushes its rows to disk after every this many blocks (about 37 MB of 240x240 rows)."""
HASH_NAME = "sha256"
Progress = Callable[[int, int], None]


def _imread_rgb() -> int | None:
    import cv2

    return getattr(cv2, "IMREAD_COLOR_RGB", None)  # OpenCV >= 4.10 decodes JPEG straight to RGB


_IMREAD_RGB = None


class BuildError(RuntimeError):
    """The dataset cannot be built; the message says why."""


NO_SPACE = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
"""Errors that mean the dataset's files do not fit: a full disk, a quota, a file size limit."""


@dataclass
class BuildConfig:
    """Everything that determines a dataset's content."""

    sessions: list[str]
    name: str = ""
    split: str = "block"
    seed: int = 0
    block_s: float = 3.0
    # ms after capture whose command labels a frame; None: per session, the measured response
    # lag of who drove it (see :func:`auto_shift_ms`)
    latency_shift_ms: float | None = None
    image_size: int = 240
    # session id -> edits to apply; None: each session's active edits at build time
    edits: dict[str, list[dict[str, Any]]] | None = None
    workers: int = 2
    # drive modes whose frames to keep; None: DEFAULT_MODES (an operator or the expert drove)
    modes: list[str] | None = None
    # keep frames whose applied forward speed is 0 (the robot stopped); off, as in the paper
    include_stopped: bool = False
    # what each frame is labelled with: "applied" (the command applied at capture, after
    # edits and the latency shift) or "expert" (the sim expert's action for that capture,
    # recorded whoever drove: automated DAgger; trims and excludes apply, relabels and the
    # latency shift do not, the label already belongs to the capture)
    label: str = "applied"
    # keep at most this many frames per second of each session (by capture time, first frame
    # first); None keeps every frame. A 30 Hz closed-loop roll-out capped at 10 keeps every
    # third frame: the paper's rate, a third of the near-duplicate frames to train on
    max_rate_hz: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def kept_modes(self) -> list[str]:
        """The drive modes whose frames are kept: ``modes``, else the defaults for the label:
        :data:`DEFAULT_MODES` for applied labels; teleop and autopilot for expert labels (the
        expert's action is the right label whoever drove: that is DAgger)."""
        if self.modes is not None:
            return list(self.modes)
        return ["teleop", "autopilot"] if self.label == "expert" else list(DEFAULT_MODES)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BuildConfig:
        known = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in known})


@dataclass
class _Plan:
    """Which frames of which session go to which row, and with which label."""

    session_ids: list[str]
    readers: list[Any]
    sessions_card: list[dict[str, Any]]
    sess: np.ndarray  # int32 (N,) session position
    frame: np.ndarray  # int64 (N,) index in the recording
    seq: np.ndarray
    capture_ns: np.ndarray
    labels: np.ndarray  # float32
    edits: dict[str, list[dict[str, Any]]] = field(default_factory=dict)


DEFAULT_MODES = ["teleop"]
"""The paper's frames are all teleoperated at 0.1 m/s: by default a dataset keeps the frames an
operator (or the sim's expert, which drives as one) was driving, and leaves out autopilot frames."""

HUMAN_REACTION_S = 0.25
"""Reaction time assumed for sessions that carry none in their metadata (the expert's default)."""


def auto_shift_ms(row: Any, idx: Any) -> float:
    """The latency shift that labels each frame of a session with the response to what it shows.

    A command given in response to capture ``k`` reaches the labels after the driver's reaction
    time, rounded up to the next tick (the agent acts once per tick), plus one tick (a frame is
    labelled with the command applied *before* it was captured). ``bench/label_latency.py``
    measures this on sim recordings, against the expert's per-frame decisions: 400 ms at
    10 frames/s and 300 ms at 30 frames/s for its 0.25 s reaction (docs/learning.md).
    The reaction time comes from the session's metadata (``reaction_delay_s``, written by
    ``sessions record``), else :data:`HUMAN_REACTION_S`; the rate from ``rate_hz``, else the
    recording's median frame interval.
    """
    meta = row.metadata or {}
    reaction = meta.get("reaction_delay_s")
    reaction = float(reaction) if isinstance(reaction, (int, float)) and reaction >= 0 else HUMAN_REACTION_S
    rate = meta.get("rate_hz")
    if not (isinstance(rate, (int, float)) and rate > 0):
        gaps = np.diff(np.asarray(idx.capture_ns, np.int64))
        rate = 1e9 / float(np.median(gaps)) if len(gaps) else 30.0
    ticks = int(np.ceil(reaction * float(rate) - 1e-6)) + 1
    return float(np.ceil(ticks * 1000.0 / float(rate) - 1e-6))


def _mode_mask(idx: Any, modes: list[str] | None) -> np.ndarray:
    """Frames whose applied label was given in one of ``modes`` (:data:`DEFAULT_MODES` for None)."""
    modes = DEFAULT_MODES if modes is None else modes
    if not modes:
        raise BuildError("no drive mode selected")
    unknown = set(modes) - set(MODES)
    if unknown:
        raise BuildError(f"unknown drive modes {sorted(unknown)}; known: {list(MODES)}")
    return np.isin(idx.mode, [MODES.index(m) for m in modes])


LABELS = ("applied", "expert")


@dataclass
class _Labels:
    labels: np.ndarray
    valid: np.ndarray


def expert_labels(session_id: str, idx: Any) -> _Labels:
    """The recorded expert action of each frame; refuses a session that carries none."""
    expert = idx.arrays.get("expert_angular")
    valid = np.isfinite(expert) if expert is not None else np.zeros(idx.n, bool)
    if not valid.any():
        raise BuildError(f"session {session_id} carries no expert labels (it was recorded without a sim expert, or "
                         "before frames carried them); build it with label 'applied', or record it again in the sim")
    return _Labels(np.where(valid, expert, 0.0).astype(np.float64), valid)


def cap_rate(capture_ns: np.ndarray, use: np.ndarray, max_rate_hz: float) -> np.ndarray:
    """The frames of ``use`` (indices, in capture order) kept at no more than ``max_rate_hz``.

    Greedy from the first frame: a frame is kept when it comes at least 3/4 of a period after
    the last kept one, so that the jitter of a real camera does not drop a frame that is due
    (a 30 Hz recording capped at 10 keeps frames 0, 3, 6, ...). Deterministic: it depends only
    on the capture times.
    """
    if not max_rate_hz > 0:
        raise BuildError(f"max_rate_hz must be > 0, got {max_rate_hz}")
    min_gap = 0.75e9 / float(max_rate_hz)
    keep, last = [], None
    for i in use.tolist():
        t = int(capture_ns[i])
        if last is None or t - last >= min_gap:
            keep.append(i)
            last = t
    return np.asarray(keep, np.int64)


def _plan(lib: Library, cfg: BuildConfig) -> _Plan:
    if not cfg.sessions:
        raise BuildError("a dataset needs at least one session")
    if len(set(cfg.sessions)) != len(cfg.sessions):
        raise BuildError("a session is listed twice")
    if cfg.latency_shift_ms is not None:
        check_shift(cfg.latency_shift_ms)
    if cfg.label not in LABELS:
        raise BuildError(f"unknown label {cfg.label!r}; use one of {list(LABELS)}")
    ids, readers, cards, parts, pinned = [], [], [], [], {}
    for pos, sid in enumerate(cfg.sessions):
        row = lib.session(sid)
        if row.status == "recording":
            raise BuildError(f"session {row.id} is still recording")
        idx = lib.index(row)
        if cfg.edits is not None:
            if row.id not in cfg.edits:
                raise BuildError(f"the config pins no edits for session {row.id}")
            edits = [ed.Edit.from_dict(e) for e in cfg.edits[row.id]]
        else:
            edits = E.active_edits(lib.catalog, row.id)
        try:
            eff = ed.apply(idx.n, edits, idx.angular)
        except ed.EditError as exc:
            raise BuildError(f"session {row.id}: {exc}") from None
        if cfg.label == "expert":
            sh: Any = expert_labels(row.id, idx)  # the expert's label belongs to its capture: no shift
            shift = 0.0
        else:
            shift = auto_shift_ms(row, idx) if cfg.latency_shift_ms is None else float(cfg.latency_shift_ms)
            try:
                sh = shift_labels(idx.capture_ns, eff.labels, check_shift(shift))
            except ValueError as exc:
                raise BuildError(f"session {row.id}: {exc}") from None
        moving = np.ones(idx.n, bool) if cfg.include_stopped else np.asarray(idx.linear) > 0
        mode_ok = _mode_mask(idx, cfg.kept_modes())
        use = np.flatnonzero(eff.keep & sh.valid & mode_ok & moving)
        before_rate = len(use)
        if cfg.max_rate_hz is not None:
            use = cap_rate(np.asarray(idx.capture_ns, np.int64), use, cfg.max_rate_hz)
        pinned[row.id] = [{k: v for k, v in e.to_dict().items() if k != "id"} for e in edits]
        ids.append(row.id)
        readers.append(FrameReader(lib.recording_path(row), idx))  # own fds: the library's cache evicts
        cards.append({
            "id": row.id, "robot_id": row.robot_id, "world": row.world, "seed": row.seed, "recording": row.path,
            "recording_bytes": lib.recording_path(row).stat().st_size, "recorded_frames": idx.n,
            "effective_frames": eff.kept, "dropped_by_shift": int((eff.keep & ~sh.valid).sum()),
            "latency_shift_ms": shift, "dropped_by_mode": int((eff.keep & ~mode_ok).sum()),
            "dropped_stopped": int((eff.keep & mode_ok & ~moving).sum()), "dropped_by_rate": before_rate - len(use),
            "frames": len(use), "edits": pinned[row.id],
            "first_seq": int(idx.seq[0]), "last_seq": int(idx.seq[-1]),
        })  # fmt: skip
        parts.append((pos, use, idx, sh.labels))
    sess = np.concatenate([np.full(len(u), p, np.int32) for p, u, _, _ in parts])
    frame = np.concatenate([u for _, u, _, _ in parts]).astype(np.int64)
    seq = np.concatenate([i.seq[u] for _, u, i, _ in parts]).astype(np.int64)
    cap = np.concatenate([i.capture_ns[u] for _, u, i, _ in parts]).astype(np.int64)
    labels = np.concatenate([lab[u] for _, u, _, lab in parts]).astype(np.float32)
    if len(frame) == 0:
        raise BuildError("the sessions have no frames left after their edits")
    return _Plan(ids, readers, cards, sess, frame, seq, cap, labels, pinned)


class _Out:
    """Where decoded rows go: the two ``.npy`` files, written with ``pwrite`` past their headers.

    The files are created (header and size) by ``np.lib.format.open_memmap``; each row is then
    written with ``os.pwrite`` straight from the array it was decoded into (or, for depth, from
    the decompressed chunk), while it is still in cache, instead of through the mapping, because
    first-touch page faults on a fresh mapping cost more than decoding the JPEG on a VM. The
    blocks are reserved up front with ``posix_fallocate`` (extending a sparse file as it is
    written ran at ~170 MB/s on ext4 here, a preallocated one at ~3 GB/s).
    """

    def __init__(self, folder: Path, n: int, size: int) -> None:
        self.size = size
        self.fds: list[int] = []
        self.offsets: list[int] = []
        self.row_bytes = (size * size * 3, size * size * 2)
        try:
            for name, dtype, shape in (("color.npy", np.uint8, (n, size, size, 3)), ("depth.npy", np.uint16, (n, size, size))):
                mm = np.lib.format.open_memmap(folder / name, mode="w+", dtype=dtype, shape=shape)
                self.offsets.append(int(mm.offset))
                size_bytes = int(mm.offset) + int(mm.nbytes)
                del mm
                fd = os.open(folder / name, os.O_WRONLY)
                self.fds.append(fd)
                try:  # reserve the blocks now: growing a sparse file block by block is 10x slower on ext4
                    os.posix_fallocate(fd, 0, size_bytes)
                except AttributeError:
                    pass
                except OSError as exc:
                    if exc.errno in NO_SPACE:
                        raise
                    # a filesystem without fallocate just writes slower
        except OSError as exc:
            self.close(sync=False)
            if exc.errno not in NO_SPACE:
                raise
            need = n * sum(self.row_bytes)
            free = shutil.disk_usage(folder).free
            raise BuildError(f"not enough disk space for the dataset: its {n:,} frames need {need / 1e9:.2f} GB, "
                             f"{free / 1e9:.2f} GB are free in {folder.parent} ({os.strerror(exc.errno or 0)}); free some "
                             f"(e.g. steerlab dataset delete) and build again. Nothing was written.") from None

    def write(self, which: int, row: int, data: memoryview) -> None:
        """Write one row (``which``: 0 color, 1 depth) from a contiguous byte view."""
        fd, off = self.fds[which], self.offsets[which] + row * self.row_bytes[which]
        while data:
            n = os.pwrite(fd, data, off)
            data, off = data[n:], off + n

    def flush(self) -> None:
        """Write the rows so far to disk now (``fdatasync``), while the workers decode the next ones,
        so that the final ``fsync`` has little left to wait for."""
        for fd in self.fds:
            os.fdatasync(fd)

    def close(self, sync: bool = True) -> None:
        for fd in self.fds:
            if sync:
                os.fsync(fd)
            os.close(fd)
        self.fds = []


def _color_row(plan: _Plan, s: int, f: int, buf: bytes | memoryview, size: int) -> np.ndarray:
    """Frame ``f`` of session ``s`` as a (size, size, 3) uint8 RGB array of its own."""
    import cv2

    global _IMREAD_RGB
    if _IMREAD_RGB is None:
        _IMREAD_RGB = _imread_rgb()
    jpeg = np.frombuffer(plan.readers[s].color_jpeg(f, buf), np.uint8)
    rgb = cv2.imdecode(jpeg, _IMREAD_RGB) if _IMREAD_RGB is not None else None
    if rgb is None:
        bgr = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)
        if bgr is None:
            raise BuildError(f"session {plan.session_ids[s]} frame {f}: color is not a decodable JPEG")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if rgb.shape[:2] != (size, size):
        rgb = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(rgb)


def _depth_row(plan: _Plan, s: int, f: int, buf: bytes | memoryview, size: int) -> np.ndarray:
    """Frame ``f`` of session ``s`` as (size, size) native uint16 mm: a view into ``buf`` where it can be."""
    d = plan.readers[s].depth_mm(f, buf)
    if not d.dtype.isnative:
        d = d.astype(np.uint16)
    if d.shape != (size, size):
        import cv2

        d = cv2.resize(np.ascontiguousarray(d), (size, size), interpolation=cv2.INTER_NEAREST)
    return np.ascontiguousarray(d)


_SCRATCH = threading.local()


def _scratch() -> list[bytearray]:
    """This worker's chunk buffers, reused block after block: the i-th chunk a block reads is
    decompressed into the i-th buffer (a fresh 1 MiB object per chunk faulted in 34 new pages a frame)."""
    bufs: list[bytearray] | None = getattr(_SCRATCH, "bufs", None)
    if bufs is None:
        bufs = _SCRATCH.bufs = []
    return bufs


def _decode_block(plan: _Plan, rows: np.ndarray, out: _Out, train: np.ndarray) -> tuple[bytes, StatsAccumulator]:
    """Decode, hash, count and write one block of consecutive rows; return its digest and statistics.

    The block's digest covers its color rows, then its depth rows (the layout of
    :func:`content_hash`). So color goes first, frame by frame: each decoded image is hashed,
    counted (training rows) and written while it is in cache; then depth the same way, straight
    from the decompressed chunks, which stay in this worker's buffers for the block.
    """
    size = out.size
    chunks: dict[tuple[int, int], bytes | memoryview] = {}
    scratch = _scratch()

    def chunk(s: int, ci: int) -> bytes | memoryview:
        key = (s, ci)
        buf = chunks.get(key)
        if buf is None:
            reader = plan.readers[s]
            need = int(reader.index.arrays["chunk_usize"][ci])
            if len(scratch) == len(chunks):
                scratch.append(bytearray(need))
            elif len(scratch[len(chunks)]) < need:
                scratch[len(chunks)] = bytearray(need)
            buf = chunks[key] = reader.chunk(ci, keep=False, into=scratch[len(chunks)])
        return buf

    lo = int(rows[0])
    where = list(zip(plan.sess[rows].tolist(), plan.frame[rows].tolist()))
    keep = train[rows].tolist()
    h = hashlib.new(HASH_NAME)
    acc = StatsAccumulator()
    # Colour rows first, then depth rows: the hash covers a block's colour bytes, then its depth bytes.
    passes = ((0, "color_chunk", _color_row, acc.add_color), (1, "depth_chunk", _depth_row, acc.add_depth))
    for array, chunk_col, decode, add in passes:
        for k, (s, f) in enumerate(where):
            row = decode(plan, s, f, chunk(s, int(plan.readers[s].index.arrays[chunk_col][f])), size)
            view = row.data.cast("B")
            h.update(view)
            if keep[k]:
                add(row)
            out.write(array, lo + k, view)
    return h.digest(), acc


_FORKED: tuple[_Plan, _Out, np.ndarray] | None = None
"""What a forked decoding process works on: set before the pool forks, inherited by its processes."""


def _decode_forked(rows: np.ndarray) -> tuple[bytes, StatsAccumulator]:
    assert _FORKED is not None, "not a forked decoding process"
    plan, out, train = _FORKED
    return _decode_block(plan, rows, out, train)


class _Pool:
    """The pool that decodes blocks: :func:`_decode_block` on threads, or forked processes."""

    def __init__(self, plan: _Plan, out: _Out, train: np.ndarray, workers: int) -> None:
        global _FORKED
        self.args = (plan, out, train)
        self.kind = "processes" if workers > 1 and _fork_is_safe() else "threads"
        self.executor: Executor
        if self.kind == "processes":
            _FORKED = self.args
            self.executor = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork"))
            self._fork_all()
        else:
            self.executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="ds-build")

    def _fork_all(self) -> None:
        """Fork every process now, with OpenCV on one thread while it forks.

        A child inherits OpenCV's thread pool as a copy of its state with none of its threads:
        any call that used it would wait forever. With one thread set, OpenCV runs serially and
        never touches the pool in a child; the parent gets its setting back once all have forked.
        """
        import cv2

        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            self.executor.submit(int).result()  # a fork-context pool forks all its processes at the first submit
        finally:
            cv2.setNumThreads(threads)

    def submit(self, rows: np.ndarray) -> Future[tuple[bytes, StatsAccumulator]]:
        if self.kind == "processes":
            return self.executor.submit(_decode_forked, rows)
        plan, out, train = self.args
        return self.executor.submit(_decode_block, plan, rows, out, train)

    def close(self) -> None:
        global _FORKED
        self.executor.shutdown(wait=True, cancel_futures=True)
        _FORKED = None


def _fork_is_safe() -> bool:
    """Forking copies only the calling thread: safe where that is the only one (no lock can be
    left held by a thread that does not exist in the child), on a platform that forks."""
    return "fork" in multiprocessing.get_all_start_methods() and threading.active_count() == 1


def content_hash(block_digests: list[bytes], labels: np.ndarray, splits: dict[str, np.ndarray], n: int, size: int) -> str:
    """The dataset's hash: over the color+depth of every row block, the labels and the splits."""
    h = hashlib.new(HASH_NAME)
    h.update(f"steerlab-dataset-v1 n={n} size={size} block={BLOCK_ROWS}\n".encode())
    for d in block_digests:
        h.update(d)
    h.update(np.ascontiguousarray(labels, "<f4").tobytes())
    for k in ("train", "val", "test"):
        h.update(k.encode())
        h.update(np.ascontiguousarray(splits[k], "<i8").tobytes())
    return h.hexdigest()


def new_dataset_id() -> str:
    return f"ds-{datetime.now(timezone.utc):%Y%m%d-%H%M%S}-{secrets.token_hex(2)}"


def build_dataset(lib: Library, cfg: BuildConfig, progress: Progress | None = None,
                  dataset_id: str | None = None, software_version: str = "") -> D.DatasetRow:  # fmt: skip
    """Build, register and return a dataset (see the module docstring)."""
    t_start = time.perf_counter()
    size = int(cfg.image_size)
    if not 16 <= size <= 1024:
        raise BuildError(f"image size {size} outside 16..1024")
    plan = _plan(lib, cfg)
    try:
        n = len(plan.frame)
        try:
            splits = make_split(cfg.split, plan.sess, plan.capture_ns, cfg.seed, cfg.block_s)
        except ValueError as exc:
            raise BuildError(str(exc)) from None
        train = np.zeros(n, bool)
        train[splits["train"]] = True
        ds_id = dataset_id or new_dataset_id()
        paths = lib.paths
        tmp = paths.tmp / f"{ds_id}.building"
        final = paths.datasets / ds_id
        if final.exists():
            raise BuildError(f"dataset folder {final} already exists")
        tmp.mkdir(parents=True, exist_ok=False)
        try:
            out = _Out(tmp, n, size)
            blocks = [np.arange(i, min(i + BLOCK_ROWS, n)) for i in range(0, n, BLOCK_ROWS)]
            digests: list[bytes] = [b""] * len(blocks)
            stats = StatsAccumulator()
            done = 0
            t_decode = time.perf_counter()
            try:
                pool = _Pool(plan, out, train, max(1, int(cfg.workers)))
                try:
                    futures = [pool.submit(b) for b in blocks]
                    try:
                        for k, fut in enumerate(futures):
                            digests[k], acc = fut.result()
                            stats.merge(acc)
                            done += len(blocks[k])
                            if (k + 1) % FLUSH_BLOCKS == 0:
                                out.flush()
                            if progress:
                                progress(done, n)
                    except BaseException:
                        for fut in futures:  # a failure or a cancel: do not decode the rest
                            fut.cancel()
                        raise
                finally:
                    pool.close()
                t_sync = time.perf_counter()
            finally:
                out.close(sync=True)
            digest = content_hash(digests, plan.labels, splits, n, size)
            elapsed = time.perf_counter() - t_start
            timing = {"plan_s": round(t_decode - t_start, 3), "decode_s": round(t_sync - t_decode, 3),
                      "sync_s": round(time.perf_counter() - t_sync, 3),
                      "decode_frames_per_s": round(n / max(t_sync - t_decode, 1e-9), 1)}
            np.save(tmp / "labels.npy", plan.labels)
            np.savez(tmp / "splits.npz", allow_pickle=False, **splits)
            np.savez(tmp / "frames.npz", session=plan.sess, frame_seq=plan.seq, capture_ns=plan.capture_ns, frame=plan.frame,
                     session_ids=np.asarray(plan.session_ids))
            st = stats.result()
            (tmp / "stats.json").write_text(json.dumps(st, indent=1))
            card = C.make_card(ds_id, digest, cfg, plan.sessions_card, plan.edits, plan.labels, splits, st,
                               {"elapsed_s": round(elapsed, 3), "frames_per_s": round(n / elapsed, 1) if elapsed else None,
                                "workers": int(cfg.workers), "pool": pool.kind, **timing},
                               software_version)
            C.write_card(tmp / "card.json", card)
            fsync_dir(tmp, files=True)
            os.replace(tmp, final)
            fsync_dir(paths.datasets)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        row = D.DatasetRow(id=ds_id, hash=digest, frames=n, path=os.path.relpath(final, paths.root), name=cfg.name, card=card,
                           sessions=plan.session_ids)
        D.insert(lib.catalog, row, [(c["id"], c["frames"]) for c in plan.sessions_card])
        return D.get(lib.catalog, ds_id) or row
    finally:
        for reader in plan.readers:
            reader.close()


def config_from_card(card: dict[str, Any], workers: int = 2) -> BuildConfig:
    """The config that rebuilds a dataset from its card (same sessions, edits, split, shift)."""
    b = card.get("build_config") or {}
    return BuildConfig(
        sessions=[s["id"] for s in card["sessions"]],
        name=str(card.get("name") or ""),
        split=card["split"]["mode"],
        seed=int(card["split"]["seed"]),
        block_s=float(card["split"].get("block_s", 3.0)),
        latency_shift_ms=_card_shift(card),
        label=str(b.get("label", "applied")),
        image_size=int(b.get("image_size", 240)),
        edits={s["id"]: list(s["edits"]) for s in card["sessions"]},
        workers=workers,
        # Cards from before the label defaults kept every mode and the stopped frames.
        modes=b["modes"] if "include_stopped" in b else (b.get("modes") or list(MODES)),
        include_stopped=bool(b.get("include_stopped", True)),
        max_rate_hz=None if b.get("max_rate_hz") is None else float(b["max_rate_hz"]),
    )


def _card_shift(card: dict[str, Any]) -> float | None:
    """The shift a card was built with: a number, or None for the per-session automatic one."""
    b = card.get("build_config") or {}
    if "latency_shift_ms" in b:
        return None if b["latency_shift_ms"] is None else float(b["latency_shift_ms"])
    return float(card.get("latency_shift_ms", 0.0))
