"""``steerlab check``: the data directory's disk use per area, and every session, dataset and run
checked against its files (:mod:`server.integrity`). Read only; exits 1 when something does not
add up, so a cron job or CI can watch a lab's data."""

from __future__ import annotations

import json
from pathlib import Path

import click

from server.cli.options import data_dir_option, open_data_dir
from server.cli.progress import Progress


def _size(n: int) -> str:
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            return f"{n / scale:.2f} {unit}" if unit == "GiB" else f"{n / scale:.1f} {unit}"
    return f"{n} B"


@click.command("check")
@click.option("--deep", is_flag=True,
              help="also index every recording (all chunks decompressed, CRCs checked) and rehash every dataset; reads every byte.")
@click.option("--json", "as_json", is_flag=True, help="print the report as JSON.")
@data_dir_option
def check(deep: bool, as_json: bool, data_dir: Path) -> None:
    """Check the data directory: disk use, and every session, dataset and run against its files.

    Nothing is changed. Each problem names the command that deals with it; the exit status is 1
    when there are any.
    """
    from server.integrity import check_data_dir

    paths, catalog = open_data_dir(data_dir)
    bar = Progress("checked", 0, "items")
    try:
        with bar:
            def progress(phase: str, done: int, total: int, name: str) -> None:
                bar.update(done, total, note=f"{phase}: {name}")

            report = check_data_dir(paths, catalog, deep=deep, progress=progress)
            bar.finish(f"checked {report.checked['sessions']} sessions, {report.checked['datasets']} datasets and "
                       f"{report.checked['runs']} runs{' (deep)' if deep else ''} in {bar.elapsed():.1f} s: "
                       f"{len(report.problems) or 'no'} problem{'' if len(report.problems) == 1 else 's'}")
    finally:
        catalog.close()
    if as_json:
        click.echo(json.dumps(report.to_dict(), indent=2))
    else:
        used = sum(a["bytes"] for a in report.usage.values())
        click.echo(f"{report.root}: {_size(used)} in use; {_size(report.disk_free)} free of {_size(report.disk_total)} on its filesystem")
        for area, a in report.usage.items():
            if a["files"]:
                click.echo(f"  {area:<11} {_size(a['bytes']):>11}  {a['files']} files")
        for p in report.problems:
            click.echo(f"{p.kind} {p.subject}: {p.detail}\n    -> {p.fix}")
        if report.ok:
            click.echo("no problems found" + ("" if deep else " (a quick check: --deep also reads every recording and dataset)"))
    if not report.ok:
        raise SystemExit(1)
