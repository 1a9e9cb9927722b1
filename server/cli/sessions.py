"""``steerlab sessions``: record unattended sessions, list and show recorded ones.

The group is meant to grow (export, import, delete...): each command is a thin wrapper
around functions here (:func:`resolve_session`, :func:`format_table`, :func:`format_detail`)
that other commands and modules can reuse, and every command takes the same
:func:`server.cli.options.data_dir_option`.
"""

from __future__ import annotations

import importlib
import json
import logging
import threading
from pathlib import Path
from typing import Any, Callable, Iterable

import click

from robot_agent.sim.views import VIEW_HELP, VIEWS
from server.catalog import Catalog
from server.catalog import sessions as db
from server.cli.options import data_dir_option, open_data_dir
from server.cli.progress import Progress
from server.settings import DataDir

def resolve_session(catalog: Catalog, ident: str) -> db.SessionRow:
    """The session whose id is ``ident`` or starts with it; a ClickException otherwise."""
    row = db.get(catalog, ident)
    if row is not None:
        return row
    matches = db.find(catalog, ident)
    if not matches:
        raise click.ClickException(f"no session {ident!r}; list them with: steerlab sessions list")
    if len(matches) > 1:
        raise click.ClickException(f"{ident!r} matches {len(matches)} sessions: " + ", ".join(r.id for r in matches[:5])
                                   + "; give more of the id")
    return matches[0]


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    m, s = divmod(int(round(seconds)), 60)
    return f"{m}:{s:02d}"


def _size(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


TABLE_COLUMNS: list[tuple[str, Callable[[db.SessionRow], str]]] = [
    ("ID", lambda r: r.id),
    ("STATUS", lambda r: r.status + ("*" if r.deleted_at else "")),
    ("FRAMES", lambda r: str(r.frames)),
    ("LOST", lambda r: str(r.lost)),
    ("DURATION", lambda r: _duration(r.duration_s)),
    ("SIZE", lambda r: _size(r.bytes)),
    ("WORLD", lambda r: r.world or "-"),
    ("OPERATOR", lambda r: r.operator or "-"),
    ("STARTED", lambda r: r.started_at),
]


def format_table(rows: Iterable[db.SessionRow], columns: list[tuple[str, Callable[[db.SessionRow], str]]] = TABLE_COLUMNS) -> str:
    """A plain-text table of sessions (``*`` after the status marks one in the trash)."""
    cells = [[h for h, _ in columns]] + [[fn(r) for _, fn in columns] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(columns))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in cells)


def format_detail(row: db.SessionRow, paths: DataDir) -> str:
    """A readable multi-line description of one session."""
    hist = "  ".join(f"{k}:{v}" for k, v in row.label_histogram.items()) or "-"
    lines = [
        f"session      {row.id}",
        f"status       {row.status}{' (recovered after a crash)' if row.recovered else ''}"
        + (f"  [in trash since {row.deleted_at}]" if row.deleted_at else ""),
        f"robot        {row.robot_id}",
        f"world/seed   {row.world or '-'} / {row.seed if row.seed is not None else '-'}",
        f"operator     {row.operator or '-'}",
        f"started      {row.started_at}",
        f"ended        {row.ended_at or '-'}",
        f"duration     {_duration(row.duration_s)} ({row.duration_s or 0:.2f} s of capture time)",
        f"frames       {row.frames}",
        f"lost         {row.lost} (gap {row.lost_gap}, queue overflow {row.lost_overflow}, crash {row.lost_crash}, "
        f"undecodable {row.lost_bad})"
        + (f"; {row.dropped_other} state/command messages dropped" if row.dropped_other else ""),
        f"file         {paths.root / row.path} ({_size(row.bytes)})",
    ]
    if row.crashed_path:
        lines.append(f"original     {paths.root / row.crashed_path} (as the crash left it)")
    if row.thumbnail:
        lines.append(f"thumbnail    {paths.root / row.thumbnail}")
    lines.append(f"labels       {hist}")
    extra = {k: v for k, v in row.metadata.items() if k not in ("operator", "world", "seed")}
    if extra:
        lines.append(f"metadata     {json.dumps(extra, sort_keys=True)}")
    if row.error:
        lines.append(f"error        {row.error}")
    return "\n".join(lines)


# Other areas' commands for this group: "module:attribute" naming a list of click commands.
# Imported on first use (they import this module for its helpers).
EXTENSIONS: list[str] = ["server.cli.sessions_curate:COMMANDS"]


class SessionsGroup(click.Group):
    """The ``sessions`` group: its own commands plus those listed in :data:`EXTENSIONS`."""

    _extended = False

    def _extend(self) -> None:
        if self._extended:
            return
        self._extended = True
        for target in EXTENSIONS:
            module_name, attr = target.split(":", 1)
            try:
                module = importlib.import_module(module_name)
            except ModuleNotFoundError as exc:
                if exc.name == module_name:
                    continue  # that area is not installed (or not written yet)
                raise
            for cmd in getattr(module, attr):
                if cmd.name not in self.commands:
                    self.add_command(cmd)

    def list_commands(self, ctx: click.Context) -> list[str]:
        self._extend()
        return super().list_commands(ctx)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        cmd = super().get_command(ctx, cmd_name)
        if cmd is None:
            self._extend()
            cmd = super().get_command(ctx, cmd_name)
        return cmd


@click.group(cls=SessionsGroup)
def sessions() -> None:
    """Recorded sessions: record unattended, list, show, and curate them."""


@sessions.command("list")
@data_dir_option
@click.option("--status", type=click.Choice(db.STATUSES), help="Only sessions with this status.")
@click.option("--robot-id", default=None, help="Only this robot's sessions.")
@click.option("--all", "include_deleted", is_flag=True, help="Include sessions in the trash.")
@click.option("--limit", type=click.IntRange(1), default=None, help="At most this many (newest first).")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
def list_cmd(data_dir: Path, status: str | None, robot_id: str | None, include_deleted: bool,
             limit: int | None, as_json: bool) -> None:  # fmt: skip
    """List sessions, newest first."""
    _, catalog = open_data_dir(data_dir)
    rows = db.list_sessions(catalog, status=status, robot_id=robot_id, include_deleted=include_deleted, limit=limit)
    if as_json:
        click.echo(json.dumps([r.to_dict() for r in rows], indent=2))
    elif rows:
        click.echo(format_table(rows))
    else:
        click.echo("no sessions")


@sessions.command("show")
@data_dir_option
@click.argument("session_id")
@click.option("--json", "as_json", is_flag=True, help="Print the catalog row as JSON.")
def show_cmd(data_dir: Path, session_id: str, as_json: bool) -> None:
    """Show one session (SESSION_ID may be a unique prefix)."""
    paths, catalog = open_data_dir(data_dir)
    row = resolve_session(catalog, session_id)
    click.echo(json.dumps(row.to_dict(), indent=2) if as_json else format_detail(row, paths))


@sessions.command("record")
@data_dir_option
@click.option("--minutes", type=click.FloatRange(min=0, min_open=True), required=True, help="Sim time to record.")
@click.option("--world", default="office", show_default=True, help="Sim world preset.")
@click.option("--seed", default=0, show_default=True, type=int, help="Sim world seed.")
@click.option("--robot-id", default="sim1", show_default=True)
@click.option("--speed", default=1.0, show_default=True, type=click.FloatRange(min=0),
              help="Sim pacing: multiple of real time; 0 = as fast as the CPU allows.")  # fmt: skip
@click.option("--rate", "rate_hz", default=30.0, show_default=True, type=click.FloatRange(1, 90), help="Frames per second.")
@click.option("--expert-noise", default=0.1, show_default=True, type=float, help="Expert steering noise (0..1).")
@click.option("--reaction-delay", default=0.25, show_default=True, type=float, help="Expert reaction delay (s).")
@click.option("--expert-view", type=click.Choice(VIEWS), default="full", show_default=True,
              help=f"What the expert perceives: {VIEW_HELP}.")
@click.option("--queue", "queue_size", default=512, show_default=True, type=click.IntRange(1), help="Recorder queue size.")
def record_cmd(data_dir: Path, minutes: float, world: str, seed: int, robot_id: str, speed: float,
               rate_hz: float, expert_noise: float, reaction_delay: float, expert_view: str,
               queue_size: int) -> None:  # fmt: skip
    """Record a session unattended: the simulator's expert drives.

    Runs a Zenoh listener and a simulated agent on a free loopback port in this process and
    records through the same recorder the server uses. Ctrl-C (or SIGTERM) ends the session
    early and cleanly.
    """
    from server.recording import RecordingManager
    from server.recording.collect import CollectConfig, collect
    from server.recording.signals import stop_on_signals

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    paths, catalog = open_data_dir(data_dir)
    rec = RecordingManager(paths, catalog, queue_size=queue_size)
    recovered = rec.recover_unfinished()
    if recovered:
        click.echo(f"recovered {len(recovered)} unfinished session(s) first: {', '.join(recovered)}")
    cfg = CollectConfig(seconds=minutes * 60, world=world, seed=seed, robot_id=robot_id, speed=speed,
                        rate_hz=rate_hz, expert_noise=expert_noise, reaction_delay_s=reaction_delay,
                        expert_view=expert_view)  # fmt: skip
    stop = threading.Event()
    planned = max(1, round(cfg.seconds * cfg.rate_hz))
    with stop_on_signals(stop), Progress(f"recording {world}", planned, "frames") as bar:
        def progress(st: dict[str, Any]) -> None:
            lost = st.get("lost_gap", 0) + st.get("lost_overflow", 0)
            bar.update(st.get("frames", 0), note=f"{st.get('duration_s', 0.0):.1f} s of sim time, {lost} lost")

        try:
            summary = collect(rec, cfg, stop=stop, progress=progress)
        finally:
            rec.close()
    if summary is None:
        click.echo("stopped before the first frame; nothing recorded", err=True)
        return
    row = db.get(catalog, summary["id"])
    assert row is not None
    click.echo(format_detail(row, paths))
    bar.finish(f"recorded {row.id}: {row.frames} frames, {_duration(row.duration_s)} min, {row.lost} lost, {_size(row.bytes)}"
               + (" (stopped early by a signal)" if stop.is_set() else ""))
