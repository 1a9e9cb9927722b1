"""``steerlab jobs``: the server's job queue from the command line, listed, cancelled, reordered.

Commands with ``--queue`` add jobs; these read and change the same catalog rows the Runs page
shows. A queued job is cancelled at once; a running one is flagged, and the server's queue
(which polls the flag twice a second) stops its process as the page's Cancel does: training
saves ``last.pt`` first, so the run resumes. A job flagged while no server runs ends cancelled
when the server starts again. ``requeue`` moves jobs to the back of the queue the same way: the
job ends and an identical one is added, which resumes where it stopped.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from server.cli.options import data_dir_option, open_data_dir

if TYPE_CHECKING:
    from server.catalog import Catalog


def _summary(progress: dict[str, Any] | None) -> str:
    """The job's last progress record in a few words (what the Runs page's progress column shows)."""
    if not progress:
        return ""
    if progress.get("type") == "step":
        return f"epoch {int(progress.get('epoch', 0)) + 1}, loss {float(progress.get('loss', 0.0)):.3g}"
    what = str(progress.get("phase") or progress.get("type") or "")
    done, total = progress.get("done"), progress.get("total")
    return f"{what} {done}/{total}" if isinstance(done, int) and isinstance(total, int) else what


@click.group()
def jobs() -> None:
    """The server's job queue: list jobs, cancel them, move them to the back."""


@jobs.command("list")
@click.option("--all", "show_all", is_flag=True, help="also finished jobs (the newest 50), not only queued and running ones.")
@click.option("--json", "as_json", is_flag=True, help="print the rows as JSON.")
@data_dir_option
def list_(show_all: bool, as_json: bool, data_dir: Path) -> None:
    """Queued and running jobs, oldest first (what runs next is at the top)."""
    from server.catalog import jobs as J

    _, catalog = open_data_dir(data_dir)
    try:
        rows = J.list_jobs(catalog, limit=50)[::-1] if show_all else J.active(catalog)
    finally:
        catalog.close()
    if as_json:
        click.echo(json.dumps([r.to_dict() for r in rows], indent=1))
        return
    if not rows:
        click.echo("no jobs" if show_all else "no queued or running jobs (--all lists finished ones)")
        return
    for r in rows:
        flag = " (cancel requested)" if r.cancel_requested and r.status == "running" else ""
        click.echo(f"{r.id:>5}  {r.status:<9} {r.kind:<10} {r.run_id or '-':<32} {_summary(r.progress)}{flag}")


@contextmanager
def _existing_jobs(data_dir: Path, job_ids: tuple[int, ...]) -> Iterator[Catalog]:
    """The catalog, once every one of ``job_ids`` is known to exist (else a one-line error and
    nothing changed); closed afterwards."""
    from server.catalog import jobs as J

    _, catalog = open_data_dir(data_dir)
    try:
        missing = [i for i in job_ids if J.get_job(catalog, i) is None]
        if missing:
            raise click.ClickException(f"no job {missing[0]}; `steerlab jobs list --all` shows them")
        yield catalog
    finally:
        catalog.close()


@jobs.command("cancel")
@click.argument("job_ids", nargs=-1, type=int, required=True)
@data_dir_option
def cancel(job_ids: tuple[int, ...], data_dir: Path) -> None:
    """Cancel JOB_IDS: queued ones at once, running ones by the server's queue (a run stays resumable)."""
    from server.catalog import jobs as J

    with _existing_jobs(data_dir, job_ids) as catalog:
        for i in job_ids:
            before = J.get_job(catalog, i)
            assert before is not None
            if before.finished:
                click.echo(f"job {i} had already ended ({before.status})")
                continue
            after = J.request_cancel(catalog, i)
            assert after is not None
            click.echo(f"job {i} ({after.kind}) " + ("cancelled" if after.status == "cancelled"
                                                    else "asked to stop; the server's queue stops it"))


@jobs.command("requeue")
@click.argument("job_ids", nargs=-1, type=int, required=True)
@data_dir_option
def requeue(job_ids: tuple[int, ...], data_dir: Path) -> None:
    """Move JOB_IDS to the back of the queue, in the order given, so the jobs behind them run
    first. Each ends (a running one is stopped by the server's queue, resumably) and an identical
    job is added; the new ids are printed."""
    from server.catalog import jobs as J

    with _existing_jobs(data_dir, job_ids) as catalog:
        for i in job_ids:
            moved = J.requeue_at_back(catalog, i)
            if moved is None:
                row = J.get_job(catalog, i)
                click.echo(f"job {i} had already ended ({row.status if row else 'gone'})")
                continue
            old, new = moved
            how = "stops and " if old.status == "running" else ""
            click.echo(f"job {i} ({old.kind}{' ' + old.run_id if old.run_id else ''}) {how}is now job {new.id}, "
                       "at the back of the queue")
