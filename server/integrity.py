"""Check a data directory: what it holds on disk, and whatever in it no longer adds up.

``steerlab check`` prints this. A lab keeps weeks of recordings here, so the check answers the
questions a person asks before trusting them: is every session's recording there, complete and
the size the catalog wrote down; is every file in ``recordings/`` and ``trash/`` some session's;
is every dataset's folder whole, and (``deep``) are its bytes still the ones its content hash
names; does every trained run still have its checkpoint. Each problem comes with the command that
deals with it. It only reads: nothing is repaired or removed (the server's start already
recovers unfinished recordings and half-deleted datasets).

The quick check reads each recording's first and last 8 bytes (MCAP's magic opens and closes a
finished file) and a directory listing, so it takes seconds for thousands of sessions; ``deep``
also indexes every recording (every chunk decompressed and its CRC checked) and rehashes every
dataset (:mod:`server.datasets.verify`), which reads every byte once.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from server.catalog import datasets as D
from server.catalog import runs as R
from server.catalog import sessions as S
from server.catalog.db import Catalog
from server.curate.frames import RecordingError, build_index
from server.curate.mcapio import MAGIC
from server.datasets.verify import verify_dataset
from server.disk import tree_size
from server.settings import DataDir

DATASET_FILES = ("card.json", "color.npy", "depth.npy", "labels.npy", "splits.npz", "stats.json")
"""What a built dataset's folder holds (``frames.npz`` too, from later builders)."""

AREAS = ("recordings", "trash", "datasets", "runs", "exports", "closedloop", "dagger", "cache", "imports", "jobs", "tmp")
"""The data directory's folders, in the order the usage table lists them."""


@dataclass(frozen=True)
class Problem:
    """Something that does not add up: what (``session``, ``file``, ``dataset``, ``run``), which
    one, what is wrong, and the command that deals with it."""

    kind: str
    subject: str
    detail: str
    fix: str


@dataclass
class Report:
    """The check's result: disk usage per area, what was checked, and the problems found."""

    root: str
    deep: bool
    disk_total: int
    disk_free: int
    usage: dict[str, dict[str, int]]
    """area -> ``bytes`` and ``files``."""
    checked: dict[str, int]
    problems: list[Problem] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "ok": self.ok}


def usage(paths: DataDir) -> dict[str, dict[str, int]]:
    """Bytes and files per area of the data directory, and the catalog's own files."""
    out = {}
    for area in AREAS:
        b, n = tree_size(paths.root / area)
        out[area] = {"bytes": b, "files": n}
    catalog = [p for p in paths.root.glob(paths.catalog.name + "*") if p.is_file()]
    out["catalog"] = {"bytes": sum(p.stat().st_size for p in catalog), "files": len(catalog)}
    return out


def _finished_mcap(path: Path) -> bool:
    """Whether the file opens and closes with MCAP's magic, as every finished recording does."""
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
        f.seek(0, os.SEEK_END)
        if f.tell() < 2 * len(MAGIC):
            return False
        f.seek(-len(MAGIC), os.SEEK_END)
        return head == MAGIC and f.read(len(MAGIC)) == MAGIC


def _sessions(paths: DataDir, catalog: Catalog, deep: bool, out: list[Problem], step: Callable[[str], None]) -> tuple[int, set[Path]]:
    """Check every session's files; return how many were checked and the files they name."""
    rows = S.list_sessions(catalog, include_deleted=True, newest_first=False)
    named: set[Path] = set()
    for row in rows:
        step(row.id)
        for rel in (row.path, row.thumbnail, row.crashed_path):
            if rel:
                named.add((paths.root / rel).resolve())
        if row.status == "recording":
            continue  # being written (or left by a server that died: its next start recovers it)
        rec = paths.root / row.path
        gone = f"`steerlab sessions purge {row.id}` removes its row" if row.deleted_at else \
            f"restore the file, or `steerlab sessions delete {row.id}` and `purge` it"
        if not rec.exists():
            out.append(Problem("session", row.id, f"recording missing: {row.path}", gone))
            continue
        try:
            size = rec.stat().st_size
            finished = _finished_mcap(rec)
        except OSError as exc:
            out.append(Problem("session", row.id, f"cannot read {row.path}: {exc.strerror or exc}",
                               "give the server's user read access to the data directory"))
            continue
        if row.bytes and size != row.bytes:
            out.append(Problem("session", row.id, f"recording is {size} bytes, the catalog recorded {row.bytes}",
                               "an edited recording is never written in place: restore the file from a backup"))
            continue
        if not finished:
            out.append(Problem("session", row.id, f"{row.path} is not a finished MCAP file (no magic at its start or end)",
                               "restore the file from a backup, or `steerlab sessions import` a repaired copy"))
            continue
        if deep:
            try:
                build_index(rec)
            except (RecordingError, OSError) as exc:
                out.append(Problem("session", row.id, str(exc), "restore the file from a backup"))
    return len(rows), named


def _orphans(paths: DataDir, named: set[Path], out: list[Problem]) -> None:
    """Recordings in ``recordings/`` or ``trash/`` that no session names."""
    for area in ("recordings", "trash"):
        folder = paths.root / area
        for p in sorted(folder.glob("*.mcap")) if folder.is_dir() else []:
            if p.resolve() not in named:
                out.append(Problem("file", f"{area}/{p.name}", "a recording no session names",
                                   f"`steerlab sessions import {p}` makes it a session; or move it out of the data directory"))


def _datasets(paths: DataDir, catalog: Catalog, deep: bool, out: list[Problem], step: Callable[[str], None]) -> int:
    rows = D.list_datasets(catalog)
    for row in rows:
        step(row.id)
        folder = paths.root / row.path
        rebuild = f"`steerlab dataset build --from-card {row.id}` rebuilds it (if its sessions remain), or `steerlab dataset delete {row.id}`"
        missing = [name for name in DATASET_FILES if not (folder / name).is_file()]
        if missing:
            what = "folder missing" if not folder.is_dir() else f"missing {', '.join(missing)}"
            out.append(Problem("dataset", row.id, f"{what} ({row.path})", rebuild))
            continue
        card_hash = row.card.get("hash")
        if card_hash != row.hash:
            out.append(Problem("dataset", row.id, f"card.json names hash {str(card_hash)[:12]}..., the catalog {row.hash[:12]}...", rebuild))
            continue
        if deep:
            check = verify_dataset(folder, row.hash)
            if not check.ok:
                got = check.error or f"files hash to {str(check.computed)[:12]}..."
                out.append(Problem("dataset", row.id, f"not the dataset its hash names: {got} (recorded {row.hash[:12]}...)", rebuild))
    return len(rows)


def _runs(paths: DataDir, catalog: Catalog, out: list[Problem]) -> int:
    rows = R.list_runs(catalog, limit=1_000_000)
    for row in rows:
        folder = paths.runs / row.id
        if not folder.is_dir():
            out.append(Problem("run", row.id, f"folder runs/{row.id} missing", "restore it from a backup"))
        elif row.epochs_done > 0 and not any((folder / name).is_file() for name in ("best.pt", "last.pt")):
            out.append(Problem("run", row.id, f"{row.epochs_done} epoch(s) trained but no best.pt or last.pt",
                               f"restore the checkpoint, or retrain: `steerlab train --dataset {row.dataset_id} ...`"))
    return len(rows)


def check_data_dir(paths: DataDir, catalog: Catalog, deep: bool = False,
                   progress: Callable[[str, int, int, str], None] | None = None) -> Report:
    """Check ``paths`` (see the module docstring); ``progress(phase, done, total, name)`` as it goes."""

    def stepper(phase: str, total: int) -> Callable[[str], None]:
        done = [0]

        def step(name: str) -> None:
            done[0] += 1
            if progress is not None:
                progress(phase, done[0], total, name)

        return step

    disk = shutil.disk_usage(paths.root)
    report = Report(root=str(paths.root), deep=deep, disk_total=disk.total, disk_free=disk.free, usage=usage(paths), checked={})
    n_sessions = len(S.list_sessions(catalog, include_deleted=True))
    report.checked["sessions"], named = _sessions(paths, catalog, deep, report.problems, stepper("sessions", n_sessions))
    _orphans(paths, named, report.problems)
    report.checked["datasets"] = _datasets(paths, catalog, deep, report.problems, stepper("datasets", len(D.list_datasets(catalog))))
    report.checked["runs"] = _runs(paths, catalog, report.problems)
    return report
