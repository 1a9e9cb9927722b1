"""Deleting a built dataset, so that its gigabytes can be had back, without ever half-deleting it.

A dataset a queued or running job needs (a build that has just written it, an export of it, a
training, evaluation or DAgger chain on it) is refused outright: the job would fail under it. A
dataset that a run in the catalog was trained on is refused too, naming the runs, unless forced:
the runs stay, but cannot be retrained or re-evaluated on it.

The order keeps a crash from leaving a listed dataset without its files:

1. in the catalog's write transaction (so that nobody queues a job on it meanwhile), check the
   above, delete the ``datasets`` and ``dataset_sessions`` rows, then rename the folder to
   ``<data>/trash/datasets/<id>-<UTC stamp>`` (same filesystem: atomic) and fsync both parent
   folders; only then commit. Anything failing before the commit rolls the rows back, and the
   folder is renamed back;
2. remove the trashed folder.

A crash after the rename but before the commit leaves the row listed and its folder in the
trash; a crash after the commit leaves a trashed folder without a row. :func:`recover` (run by
the server at start and before every deletion) puts the first back and removes the second, so
the dataset is either listed and complete, or gone. Recordings are never touched, nor exports.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from server.catalog import datasets as D
from server.catalog import jobs as J
from server.catalog import runs as R
from server.catalog.db import Catalog
from server.catalog.jobs import JobRow
from server.disk import tree_size
from server.durable import fsync_dir
from server.settings import DataDir

log = logging.getLogger(__name__)

TRASH = "datasets"
"""The folder of ``<data>/trash/`` that deleted datasets pass through."""
_TRASHED = re.compile(r"^(?P<id>.+)-(?P<stamp>\d{8}T\d{12}Z)(?:\.\d+)?$")
"""A trashed folder's name: the dataset id, a dash, the UTC time of the deletion (and ``.N`` if
two deletions of one id fell in the same microsecond)."""
_LISTED = 10
"""How many runs or jobs an error names before it says "and N more"."""


class DatasetNotFound(LookupError):
    """No dataset has that id."""


class DeleteRefused(Exception):
    """The dataset may not be deleted now; the message says why and what to do."""


class DatasetInUse(DeleteRefused):
    """Runs in the catalog use the dataset; forcing deletes it anyway."""

    def __init__(self, dataset_id: str, runs: list[str]) -> None:
        self.runs = runs
        super().__init__(f"dataset {dataset_id} is used by {_names('run', runs)}; force the deletion to delete it "
                         f"anyway (steerlab dataset delete --force, or ?force=true): the runs stay, but cannot be "
                         f"retrained or evaluated on it")  # fmt: skip


class DatasetBusy(DeleteRefused):
    """A queued or running job needs the dataset; forcing does not help."""

    def __init__(self, dataset_id: str, jobs: list[JobRow]) -> None:
        self.jobs = [j.id for j in jobs]
        what = ", ".join(f"{j.kind} job {j.id} ({j.status})" for j in jobs[:_LISTED])
        more = f" and {len(jobs) - _LISTED} more" if len(jobs) > _LISTED else ""
        super().__init__(f"dataset {dataset_id} is needed by {what}{more}; wait for it to end or cancel it, "
                         f"then delete the dataset (forcing does not override this)")  # fmt: skip


@dataclass(frozen=True)
class Deleted:
    """What a deletion removed."""

    id: str
    path: str
    """The folder it had, relative to the data directory."""
    frames: int
    bytes: int
    """The size of the files removed (0 when the folder was already missing)."""
    runs: list[str] = field(default_factory=list)
    """Runs that used it and still name it (a forced deletion)."""
    folder_missing: bool = False
    """The folder was already gone; only the row was removed."""
    leftover: str | None = None
    """A trashed folder that could not be removed (removed at the server's next start), else None."""

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "path": self.path, "frames": self.frames, "bytes": self.bytes, "runs": list(self.runs),
                "folder_missing": self.folder_missing, "leftover": self.leftover}  # fmt: skip


def _names(what: str, items: list[str]) -> str:
    """"run a" / "runs a, b and 3 more"."""
    shown = ", ".join(items[:_LISTED])
    more = f" and {len(items) - _LISTED} more" if len(items) > _LISTED else ""
    return f"{what}{'s' if len(items) != 1 else ''} {shown}{more}"


def trash_dir(paths: DataDir) -> Path:
    """``<data>/trash/datasets/``: where a deleted dataset's folder waits to be removed."""
    return paths.trash / TRASH


def _folder(paths: DataDir, row: D.DatasetRow) -> Path:
    """The dataset's folder, refused unless it is ``<data>/datasets/<id>``: a row's path is never
    followed to anything else (a recording, a folder outside the data directory), and the trash
    name, made from the folder's, gives the id back to :func:`recover`."""
    folder = paths.root / row.path
    if folder.name != row.id or folder.parent.resolve() != paths.datasets.resolve():
        raise DeleteRefused(f"dataset {row.id}'s folder {folder} is not {paths.datasets / row.id}; not deleting it")
    return folder


def _same_folder(named: str, folder: Path) -> bool:
    """Whether a run config's ``dataset`` path names ``folder``. A relative path was relative to the
    directory of the process that made the run, unknown now, so a folder of the same name directly
    in a ``datasets`` folder counts too: a false match only refuses a deletion."""
    p = Path(named)
    try:
        if p.resolve() == folder.resolve():
            return True
    except OSError:
        pass
    return p.name == folder.name and p.parent.name == folder.parent.name


def runs_using(paths: DataDir, catalog: Catalog, row: D.DatasetRow,
               refs: list[tuple[str, str, str]] | None = None) -> list[str]:
    """Ids of the runs whose dataset is ``row``: by its id, or by its folder in their config
    (``refs``, :func:`server.catalog.runs.dataset_refs`, read once when many rows are asked)."""
    folder = paths.root / row.path
    refs = R.dataset_refs(catalog) if refs is None else refs
    return [run_id for run_id, ds_id, named in refs if ds_id == row.id or (named and _same_folder(named, folder))]


def runs_by_dataset(paths: DataDir, catalog: Catalog, rows: list[D.DatasetRow]) -> dict[str, list[str]]:
    """dataset id -> the runs that use it, for a list of datasets: what the Datasets page shows
    and names before a deletion that must be forced."""
    refs = R.dataset_refs(catalog)
    return {row.id: runs_using(paths, catalog, row, refs) for row in rows}


def _dagger_datasets(paths: DataDir, dagger_id: object) -> set[str]:
    """The dataset a DAgger chain's iteration in progress aggregated (``pending`` in its
    ``dagger.json``), which it trains on when it resumes. Finished iterations' datasets are not
    needed again: each iteration aggregates anew from the sessions, so they may be deleted (their
    runs then stay, as for any forced deletion) to free the disk while the chain goes on."""
    import json

    if not isinstance(dagger_id, str) or not dagger_id or "/" in dagger_id or dagger_id.startswith("."):
        return set()
    try:
        state = json.loads((paths.root / "dagger" / dagger_id / "dagger.json").read_text())
    except (OSError, ValueError):
        return set()
    pending = state.get("pending")
    found = pending.get("dataset") if isinstance(pending, dict) else None
    return {found} if isinstance(found, str) else set()


def jobs_using(paths: DataDir, catalog: Catalog, row: D.DatasetRow, runs: list[str]) -> list[JobRow]:
    """The queued and running jobs that need ``row``: an export of it, a build that has written it
    (its end record names it before the job is marked done), a job on one of ``runs`` (training,
    evaluation, reports, model export, a DAgger chain from it), a DAgger chain whose iteration in
    progress aggregated it."""
    out = []
    for job in J.active(catalog):
        p = job.progress or {}
        named = {job.args.get("dataset_id"), p.get("dataset_id"), p.get("dataset")}
        if job.kind == "dagger":
            named |= _dagger_datasets(paths, job.args.get("dagger_id"))
        on_run = {job.run_id, job.args.get("run_id"), job.args.get("from_run")} & set(runs)
        if row.id in named or on_run:
            out.append(job)
    return out



def _trash_name(paths: DataDir, folder: Path) -> Path:
    """A free ``<data>/trash/datasets/<id>-<stamp>`` path for the dataset folder ``folder``
    (named by its id, which :func:`recover` reads back)."""
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
    dest = trash_dir(paths) / f"{folder.name}-{stamp}"
    n = 1
    while dest.exists():
        dest = trash_dir(paths) / f"{folder.name}-{stamp}.{n}"
        n += 1
    return dest


def delete_dataset(paths: DataDir, catalog: Catalog, dataset_id: str, force: bool = False) -> Deleted:
    """Delete the dataset ``dataset_id`` (an exact id) as the module docstring says.

    Raises :class:`DatasetNotFound`, :class:`DatasetBusy` (a job needs it), :class:`DatasetInUse`
    (runs use it and ``force`` is false) or :class:`DeleteRefused` (its folder is not where
    datasets live); OSError if the folder cannot be moved (nothing is deleted then).
    """
    recover(paths, catalog)
    trash_dir(paths).mkdir(parents=True, exist_ok=True)
    moved: list[Path] = []
    found: dict[str, Any] = {}

    def inside(row: D.DatasetRow) -> None:
        folder = _folder(paths, row)
        runs = runs_using(paths, catalog, row)
        jobs = jobs_using(paths, catalog, row, runs)
        if jobs:
            raise DatasetBusy(row.id, jobs)
        if runs and not force:
            raise DatasetInUse(row.id, runs)
        found.update(runs=runs, missing=not folder.exists(), bytes=tree_size(folder)[0])
        if folder.exists():
            dest = _trash_name(paths, folder)
            os.rename(folder, dest)  # atomic; EXDEV if trash/ were another filesystem: nothing moved, all rolled back
            moved.append(dest)
            fsync_dir(folder.parent)
            fsync_dir(dest.parent)

    try:
        row = D.delete(catalog, dataset_id, inside)
    except BaseException:
        if moved:  # the commit failed after the move: the row is still there, so the folder goes back
            try:
                recover(paths, catalog)
            except Exception:  # noqa: BLE001 - the next start's recovery tries again
                log.exception("could not put dataset %s back from %s", dataset_id, moved[0])
        raise
    if row is None:
        raise DatasetNotFound(f"no dataset {dataset_id!r}")
    leftover = None
    if moved:
        shutil.rmtree(moved[0], ignore_errors=True)
        if moved[0].exists():
            leftover = os.path.relpath(moved[0], paths.root)
            log.warning("dataset %s is deleted, but %s could not be removed yet", row.id, moved[0])
    return Deleted(id=row.id, path=row.path, frames=row.frames, bytes=int(found.get("bytes", 0)), runs=found.get("runs", []),
                   folder_missing=bool(found.get("missing")), leftover=leftover)  # fmt: skip


def recover(paths: DataDir, catalog: Catalog) -> list[str]:
    """Finish or undo the deletions a crash cut short; return one line per folder handled.

    A trashed folder whose dataset is still listed (the crash came before the commit) is renamed
    back, when its place is free; one whose dataset is gone is removed. The decisions are taken
    under the catalog's write lock, so a deletion in flight in another process commits or rolls
    back first; the removals come after, outside it.
    """
    where = trash_dir(paths)
    if not where.is_dir():
        return []
    entries = [(p, m["id"]) for p in sorted(where.iterdir()) if p.is_dir() and (m := _TRASHED.match(p.name))]
    if not entries:
        return []
    done: list[str] = []
    remove: list[Path] = []
    with catalog.transaction():
        for p, ds_id in entries:
            row = D.get(catalog, ds_id)
            if row is None:
                remove.append(p)
                continue
            try:
                folder = _folder(paths, row)
            except DeleteRefused:
                continue
            if not folder.exists():
                os.rename(p, folder)
                fsync_dir(folder.parent)
                done.append(f"dataset {ds_id}: its deletion did not finish; restored from {p}")
    for p in remove:
        shutil.rmtree(p, ignore_errors=True)
        if not p.exists():
            done.append(f"dataset {p.name}: removed the folder its deletion left in the trash")
    return done
