"""Curation commands of ``steerlab sessions``: export, import, delete, restore, purge, edit, undo, redo.

The group itself (with ``list`` and ``show``) is :mod:`server.cli.sessions`; these commands
are added to it with ``sessions.add_command(...)`` (see :data:`COMMANDS`). Every failure is a
one-line ``click.ClickException`` naming the session and the reason.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import click

from server.cli.options import data_dir_option, open_data_dir


@contextmanager
def _library(data_dir: Path) -> Iterator[Any]:
    """A curation Library on the data directory; curation errors become ClickExceptions."""
    from server.curate.edit_rules import EditError
    from server.curate.session_export import ExportError
    from server.curate.frames import RecordingError
    from server.curate.importer import ImportError_
    from server.curate.library import Library, SessionNotFound, SessionStateError

    paths, catalog = open_data_dir(data_dir)
    lib = Library(paths, catalog)
    try:
        yield lib
    except (EditError, ExportError, RecordingError, ImportError_, SessionNotFound, SessionStateError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    finally:
        lib.close()
        catalog.close()


def _print_edits(view: dict[str, Any]) -> None:
    click.echo(f"{view['recorded']} frames recorded, {view['effective']} effective "
               f"({view['removed']} removed, {view['relabeled']} relabeled); "
               f"undo {view['can_undo']}, redo {view['can_redo']}")  # fmt: skip
    for e in view["edits"]:
        what = f"removes {e['removes']}" if e["kind"] != "relabel" else f"changes {e['changes']} of {e['frames']}"
        extra = f" -> {e['angular']:+.1f} rad/s" if e["kind"] == "relabel" else ""
        sup = " (superseded)" if e["superseded"] else ""
        click.echo(f"  #{e['id']:<4} {e['kind']:<8} [{e['start']}, {e['end']}){extra}: {what}{sup}")


@click.command("export")
@data_dir_option
@click.argument("session_id")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Output file [default: <data>/exports/<id>.edited.mcap].")
@click.option("--force", is_flag=True, help="Overwrite the output if it exists.")
@click.option("--rosbag2", "bag_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Write a rosbag2 folder (metadata.yaml + MCAP storage) here instead of one MCAP file.")
def export_cmd(data_dir: Path, session_id: str, output: Path | None, force: bool, bag_dir: Path | None) -> None:
    """Write a new MCAP (or rosbag2 folder) with the session's edits applied (the recording is never changed)."""
    from server.catalog import edits as E
    from server.curate.session_export import export_session
    from server.curate.rosbag2 import write_bag

    if bag_dir is not None and output is not None:
        raise click.UsageError("give either -o FILE or --rosbag2 DIR")
    with _library(data_dir) as lib:
        row = lib.session(session_id)
        idx, eff = lib.effective(row)
        edits = E.active_edits(lib.catalog, row.id)
        if bag_dir is not None:
            res = write_bag(bag_dir, lambda dest: export_session(lib.recording_path(row), idx, eff, edits, dest, row.id),
                            overwrite=force)  # fmt: skip
            click.echo(f"{bag_dir}: rosbag2 (mcap) with {res.frames} of {idx.n} frames, {res.messages} messages")
            return
        dest = output or lib.paths.exports / f"{row.id}.edited.mcap"
        res = export_session(lib.recording_path(row), idx, eff, edits, dest, row.id, overwrite=force)
        click.echo(f"{res.path}: {res.frames} of {idx.n} frames, {res.messages} messages, {res.bytes / 1e6:.1f} MB")


@click.command("import")
@data_dir_option
@click.argument("path", type=click.Path(exists=True, path_type=Path))
@click.option("--color-topic", default=None, help="Color topic (CompressedImage, or Image rgb8/bgr8).")
@click.option("--depth-topic", default=None, help="Depth topic (Image 16UC1 mm or 32FC1 m).")
@click.option("--cmd-topic", default=None, help="Command topic (Twist or TwistStamped).")
@click.option("--camera-info-topic", default=None, help="CameraInfo topic for the intrinsics (optional).")
@click.option("--robot-id", default="imported", show_default=True)
@click.option("--max-skew-ms", default=20.0, show_default=True, type=click.FloatRange(0, 1000, min_open=True),
              help="Largest color/depth time difference that still pairs them.")
def import_cmd(data_dir: Path, path: Path, color_topic: str | None, depth_topic: str | None, cmd_topic: str | None,
               camera_info_topic: str | None, robot_id: str, max_skew_ms: float) -> None:  # fmt: skip
    """Import an MCAP file or a rosbag2 folder (ours, or any ROS 2 bag, topics guessed or given) as a new session."""
    from server.curate.importer import TopicMap, import_mcap

    with _library(data_dir) as lib, _ImportBars(path.name) as bars:
        res = import_mcap(lib.paths, lib.catalog, path, TopicMap(color_topic, depth_topic, cmd_topic, camera_info_topic),
                          robot_id=robot_id, max_skew_ms=max_skew_ms, progress=bars.update)  # fmt: skip
        skipped = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in res.skipped.items() if v)
        bars.finish(f"imported {res.frames} frames as {res.session_id} ({res.kind}) in {bars.elapsed():.1f} s"
                    + (f"; skipped {skipped}" if skipped else ""))  # fmt: skip
        click.echo(res.session_id)


class _ImportBars:
    """One progress line per phase of an import (reading the messages, writing the frames), then
    the summary; on stderr, so stdout carries only the new session's id."""

    def __init__(self, name: str) -> None:
        import time

        self.name, self.t0 = name, time.monotonic()
        self.phase = ""
        self.bar: Any = None

    def __enter__(self) -> _ImportBars:
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.bar is not None:
            self.bar.__exit__(*exc)

    def update(self, phase: str, done: int, total: int) -> None:
        """The importer's progress callback."""
        from server.cli.progress import Progress

        if phase != self.phase:
            if self.bar is not None:
                self.bar.finish(f"{self.phase} {self.name}: {int(self.bar.done):,} done")
            self.phase = phase
            self.bar = Progress(f"{phase} {self.name}", total, "messages" if phase == "reading" else "frames")
        self.bar.update(done, total)

    def elapsed(self) -> float:
        import time

        return time.monotonic() - self.t0

    def finish(self, summary: str) -> None:
        if self.bar is not None:
            self.bar.finish(summary)
            self.bar = None
        else:
            click.echo(summary, err=True)


@click.command("delete")
@data_dir_option
@click.argument("session_ids", nargs=-1, required=True)
def delete_cmd(data_dir: Path, session_ids: tuple[str, ...]) -> None:
    """Move sessions to the trash (<data>/trash/); `restore` brings one back, `purge` frees the disk."""
    with _library(data_dir) as lib:
        for session_id in session_ids:
            row = lib.trash(session_id)
            click.echo(f"{row.id} moved to the trash ({row.path})")


def _gib(n: int) -> str:
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


@click.command("purge")
@data_dir_option
@click.argument("session_ids", nargs=-1)
@click.option("--all", "everything", is_flag=True, help="every session in the trash.")
@click.option("--older-than", "days", type=click.FloatRange(0), default=None,
              help="with --all: only sessions trashed at least this many days ago.")
@click.option("--yes", is_flag=True, help="do not ask before deleting.")
def purge_cmd(data_dir: Path, session_ids: tuple[str, ...], everything: bool, days: float | None, yes: bool) -> None:
    """Delete sessions in the trash for good, to free the disk (no undo).

    Only sessions already in the trash (`sessions delete`) are purged, each named by its whole id.
    Datasets built from them keep their frames; `dataset build --from-card` can no longer rebuild
    those datasets.
    """
    from datetime import datetime, timedelta, timezone

    from server.catalog import sessions as S

    if bool(session_ids) == everything:
        raise click.UsageError("name the sessions to purge, or give --all (the whole trash)")
    if days is not None and not everything:
        raise click.UsageError("--older-than goes with --all")
    with _library(data_dir) as lib:
        if everything:
            cutoff = None if days is None else datetime.now(timezone.utc) - timedelta(days=days)
            rows = [r for r in S.list_sessions(lib.catalog, include_deleted=True, newest_first=False)
                    if r.deleted_at and (cutoff is None or datetime.fromisoformat(r.deleted_at.replace("Z", "+00:00")) <= cutoff)]
        else:
            rows = [lib.session(i) for i in session_ids]
            for given, row in zip(session_ids, rows):
                if row.id != given:
                    raise click.ClickException(f"no session {given!r}: a purge needs the whole id ({row.id}?), "
                                               "as it cannot be undone")
            kept = [r.id for r in rows if not r.deleted_at]
            if kept:  # checked for all before any is purged: a refused command changes nothing
                raise click.ClickException(f"session {kept[0]} is not in the trash; `steerlab sessions delete {kept[0]}` "
                                           "moves it there first")
        if not rows:
            click.echo("nothing to purge: the trash has no such session", err=True)
            return
        size = sum(r.bytes for r in rows)
        if not yes:
            click.confirm(f"delete {len(rows)} session(s) from the trash for good ({_gib(size)})?", abort=True, err=True)
        freed = 0
        for r in rows:
            n = lib.purge(r.id)
            freed += n
            click.echo(f"{r.id} purged ({_gib(n)})")
        click.echo(f"purged {len(rows)} session(s) from the trash, freed {_gib(freed)}", err=True)


@click.command("restore")
@data_dir_option
@click.argument("session_id")
def restore_cmd(data_dir: Path, session_id: str) -> None:
    """Bring a session back from the trash."""
    with _library(data_dir) as lib:
        row = lib.restore(session_id)
        click.echo(f"{row.id} restored ({row.path})")


@click.command("edit")
@data_dir_option
@click.argument("session_id")
@click.argument("kind", type=click.Choice(["trim", "exclude", "relabel", "list"]))
@click.argument("start", type=int, required=False)
@click.argument("end", type=int, required=False)
@click.option("--angular", type=float, default=None, help="relabel: the steering level (rad/s).")
@click.option("--note", default="", help="Why (kept with the edit).")
@click.option("--json", "as_json", is_flag=True)
def edit_cmd(data_dir: Path, session_id: str, kind: str, start: int | None, end: int | None, angular: float | None,
             note: str, as_json: bool) -> None:  # fmt: skip
    """Add an edit on frames [START, END) (indices in the recording), or `list` them."""
    from server.curate.edit_rules import Edit

    with _library(data_dir) as lib:
        if kind != "list":
            if start is None or end is None:
                raise click.UsageError(f"{kind} needs START and END")
            lib.add_edit(session_id, Edit(kind, start, end, angular, None, note))
        view = lib.edits_view(lib.session(session_id))
        click.echo(json.dumps(view, indent=1)) if as_json else _print_edits(view)


@click.command("undo")
@data_dir_option
@click.argument("session_id")
def undo_cmd(data_dir: Path, session_id: str) -> None:
    """Undo the session's latest edit."""
    with _library(data_dir) as lib:
        row = lib.undo(session_id)
        click.echo(f"undid #{row.id} {row.kind} [{row.start}, {row.end})" if row else "nothing to undo")
        _print_edits(lib.edits_view(lib.session(session_id)))


@click.command("redo")
@data_dir_option
@click.argument("session_id")
def redo_cmd(data_dir: Path, session_id: str) -> None:
    """Redo the edit undone last."""
    with _library(data_dir) as lib:
        row = lib.redo(session_id)
        click.echo(f"redid #{row.id} {row.kind} [{row.start}, {row.end})" if row else "nothing to redo")
        _print_edits(lib.edits_view(lib.session(session_id)))


# For server/cli/sessions.py: ``for cmd in COMMANDS: sessions.add_command(cmd)``.
COMMANDS = [export_cmd, import_cmd, delete_cmd, restore_cmd, purge_cmd, edit_cmd, undo_cmd, redo_cmd]
