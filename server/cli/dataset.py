"""``steerlab dataset``: build, list, show, export and delete datasets.

``build`` runs in this process with a progress bar (the web UI runs the same build as a job).
``build --from-card`` rebuilds a dataset from its card and says whether the content hash
matches: datasets are reproducible. ``delete`` frees a dataset's disk space; it refuses while a
job needs the dataset, and while runs use it unless ``--force``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from server.cli.options import data_dir_option, open_data_dir
from server.cli.progress import Progress
from server.cli.sessions import resolve_session


def _resolve(catalog: Any, ident: str) -> Any:
    from server.catalog import datasets as D

    row = D.get(catalog, ident)
    if row is not None:
        return row
    found = D.find(catalog, ident)
    if len(found) != 1:
        raise click.ClickException(f"no dataset {ident!r}; list them with: steerlab dataset list" if not found else
                                   f"{ident!r} matches {len(found)} datasets ({', '.join(r.id for r in found[:5])}); give more of the id")
    return found[0]


@click.group()
def dataset() -> None:
    """Build datasets from curated sessions; list, show, export and delete them."""


@dataset.command("build")
@data_dir_option
@click.argument("sessions", nargs=-1)
@click.option("--name", default="", help="A name to remember it by.")
@click.option("--split", "split_mode", type=click.Choice(["block", "random"]), default="block", show_default=True,
              help="block: contiguous blocks per session (no leakage); random: the paper's per-frame split.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--block-s", default=3.0, show_default=True, type=click.FloatRange(0, 600, min_open=True),
              help="Block length in seconds (block split).")
@click.option("--latency-ms", "latency", default=None, type=click.FloatRange(0, 2000),
              help="Label each frame with the command applied this long after its capture "
                   "[default: auto, each session's response lag: its driver's reaction time rounded up to a tick, plus a tick].")
@click.option("--include-stopped", is_flag=True, help="Keep frames where the robot stood still (left out by default).")
@click.option("--workers", default=2, show_default=True, type=click.IntRange(1, 64), help="Decoding workers (processes or threads).")
@click.option("--from-card", "from_card", default=None,
              help="Rebuild from a card: a dataset id, its folder or a card.json (ignores the other options).")
@click.option("--all-sessions", is_flag=True, help="Use every complete or recovered session not in the trash.")
@click.option("--mode", "modes", multiple=True, type=click.Choice(["teleop", "autopilot", "stop"]),
              help="Keep only frames labelled in this drive mode (repeatable) [default: teleop, i.e. an operator "
                   "or the sim expert drove; add --mode autopilot to keep autopilot frames too; with --label expert: "
                   "teleop and autopilot].")
@click.option("--label", type=click.Choice(["applied", "expert"]), default="applied", show_default=True,
              help="Label frames with the command applied at capture, or with the sim expert's action for that "
                   "capture (recorded whoever drove: automated DAgger); sessions without expert labels are refused.")
@click.option("--max-rate", "max_rate", default=None, type=click.FloatRange(0, 1000, min_open=True),
              help="Keep at most this many frames per second of each session (e.g. 10 for a 30 Hz recording: "
                   "every third frame) [default: every frame].")
def build_cmd(data_dir: Path, sessions: tuple[str, ...], name: str, split_mode: str, seed: int, block_s: float,
              latency: float | None, include_stopped: bool, workers: int, from_card: str | None, all_sessions: bool,
              modes: tuple[str, ...], label: str, max_rate: float | None) -> None:  # fmt: skip
    """Build a dataset from SESSIONS (ids or unique prefixes), with their edits applied."""
    from server.catalog import sessions as S
    from server.curate.frames import RecordingError
    from server.curate.library import Library, SessionNotFound
    from server.datasets.build import (
        BuildConfig,
        BuildError,
        build_dataset,
        config_from_card,
    )
    from server.datasets.card import read_card

    paths, catalog = open_data_dir(data_dir)
    lib = Library(paths, catalog)
    try:
        expect = None
        if from_card:
            p = Path(from_card)
            card = read_card(p) if p.exists() else _resolve(catalog, from_card).card
            cfg, expect = config_from_card(card, workers), card.get("hash")
        else:
            ids = list(sessions)
            if all_sessions:
                ids += [r.id for r in S.list_sessions(catalog, status=("complete", "recovered"), newest_first=False)]
            if not ids:
                raise click.UsageError("name at least one session (or --all-sessions)")
            ids = [resolve_session(catalog, i).id for i in ids]  # a unique prefix -> the id; else one line with the fix
            cfg = BuildConfig(sessions=list(dict.fromkeys(ids)), name=name, split=split_mode, seed=seed, block_s=block_s,
                              latency_shift_ms=latency, workers=workers, modes=list(modes) or None,
                              include_stopped=include_stopped, label=label, max_rate_hz=max_rate)  # fmt: skip
        with Progress("building", 0, "frames") as bar:
            row = build_dataset(lib, cfg, lambda done, total: bar.update(done, total))
            b = row.card.get("build", {})
            c = row.card["counts"]
            bar.finish(f"built {row.id}: {row.frames} frames (train {c['train']}, val {c['val']}, test {c['test']}) in "
                       f"{b.get('elapsed_s')} s, {b.get('frames_per_s')} frames/s, hash {row.hash[:12]}")  # fmt: skip
        click.echo(row.id)
        if expect is not None:
            click.echo("reproduces the card's hash" if expect == row.hash else f"DIFFERS from the card's hash {expect}")
            if expect != row.hash:
                raise SystemExit(1)
    except (BuildError, RecordingError, SessionNotFound, ValueError, FileNotFoundError) as exc:
        raise click.ClickException(str(exc)) from None
    finally:
        lib.close()
        catalog.close()


@dataset.command("list")
@data_dir_option
@click.option("--json", "as_json", is_flag=True)
def list_cmd(data_dir: Path, as_json: bool) -> None:
    """Datasets, newest first."""
    from server.catalog import datasets as D

    _, catalog = open_data_dir(data_dir)
    rows = D.list_datasets(catalog)
    if as_json:
        click.echo(json.dumps([r.to_dict(with_card=False) for r in rows], indent=1))
        return
    click.echo(f"{'id':<26} {'frames':>7} {'split':<7} {'shift':>6}  {'hash':<12}  sessions  name")
    for r in rows:
        sp = r.card.get("split", {})
        click.echo(f"{r.id:<26} {r.frames:>7} {sp.get('mode', ''):<7} {_shift_text(r.card.get('latency_shift_ms', 0)):>7}  "
                   f"{r.hash[:12]}  {len(r.sessions):>8}  {r.name}")  # fmt: skip
    catalog.close()


@dataset.command("show")
@data_dir_option
@click.argument("dataset_id")
@click.option("--json", "as_json", is_flag=True, help="Print the whole card.")
def show_cmd(data_dir: Path, dataset_id: str, as_json: bool) -> None:
    """A dataset's card: counts, label distribution, sessions and edits, split, stats."""
    paths, catalog = open_data_dir(data_dir)
    row = _resolve(catalog, dataset_id)
    catalog.close()
    card = row.card
    if as_json:
        click.echo(json.dumps(card, indent=1))
        return
    c, sp = card["counts"], card["split"]
    blocks = f" blocks of {sp['block_s']:g}s" if sp["mode"] == "block" else ""
    click.echo(f"{row.id}  {row.name}\n  path   {paths.root / row.path}\n  hash   {row.hash}\n  frames {c['total']} "
               f"(train {c['train']}, val {c['val']}, test {c['test']})\n  split  {sp['mode']} seed {sp['seed']}"
               f"{blocks}; latency shift "
               f"{_shift_text(card['latency_shift_ms'])}\n  built  {card['created_at']} by steerlab {card['software_version']}")  # fmt: skip
    click.echo("  labels " + "  ".join(f"{k}:{v}" for k, v in card["label_distribution"]["all"].items()))
    st = card["stats"]
    click.echo(f"  stats  rgb mean {[round(x, 1) for x in st['rgb_mean']]} std {[round(x, 1) for x in st['rgb_std']]}, "
               f"depth {st['depth_mean']:.0f} ± {st['depth_std']:.0f} mm")  # fmt: skip
    for s in card["sessions"]:
        click.echo(f"  - {s['id']}: {s['frames']} of {s['recorded_frames']} frames, {len(s['edits'])} edits")


@dataset.command("export")
@data_dir_option
@click.argument("dataset_id")
@click.option("--format", "fmt", type=click.Choice(["lerobot", "numpy"]), default="lerobot", show_default=True)
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None,
              help="Output folder [default: <data>/exports/<id>-<format>].")
def export_cmd(data_dir: Path, dataset_id: str, fmt: str, output: Path | None) -> None:
    """Export as a LeRobot v3.0 dataset (needs pyarrow) or plain NumPy + PNG files."""
    from server.datasets.export_lerobot import ExportUnavailable
    from server.datasets.exports import export_dataset, export_folder

    paths, catalog = open_data_dir(data_dir)
    row = _resolve(catalog, dataset_id)
    catalog.close()
    out = output or export_folder(paths, row.id, fmt)
    folder = paths.root / row.path
    try:
        with Progress(f"exporting {row.id} ({fmt})", max(row.frames, 1), "frames") as bar:
            res = export_dataset(fmt, folder, out, progress=lambda d, t: bar.update(d, t))
            bar.finish(f"exported {row.id}: {res['frames']} frames ({fmt}) in {bar.elapsed():.1f} s to {res['path']}")
    except (ExportUnavailable, FileExistsError, FileNotFoundError) as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(res["path"])


@dataset.command("delete")
@data_dir_option
@click.argument("dataset_id", metavar="DATASET")
@click.option("--force", is_flag=True, help="Delete it even though runs use it (the runs stay). Never while a job needs it.")
def delete_cmd(data_dir: Path, dataset_id: str, force: bool) -> None:
    """Delete DATASET (an id or unique prefix): its catalog row and its folder. Recordings are kept.

    Refused while a queued or running job needs it, and while runs use it unless --force.
    """
    from server.datasets.delete import DatasetNotFound, DeleteRefused, delete_dataset

    paths, catalog = open_data_dir(data_dir)
    try:
        row = _resolve(catalog, dataset_id)
        res = delete_dataset(paths, catalog, row.id, force=force)
    except (DatasetNotFound, DeleteRefused) as exc:
        raise click.ClickException(str(exc)) from None
    except OSError as exc:
        raise click.ClickException(f"dataset {dataset_id} was not deleted: its folder could not be moved ({exc})") from None
    finally:
        catalog.close()
    note = " (its folder was already missing)" if res.folder_missing else ""
    if res.runs:
        note += f"; still named by {len(res.runs)} run{'s' if len(res.runs) != 1 else ''}: {', '.join(res.runs[:10])}"
    if res.leftover:
        note += f"; {res.leftover} is left to remove (the server's next start does)"
    click.echo(f"deleted {res.id}: {res.frames} frames, {_size_text(res.bytes)}{note}")


def _size_text(n: int) -> str:
    """Bytes for people: "3.2 GB", "512 kB"."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} bytes"


def _shift_text(shift: object) -> str:
    """A card's latency shift for a table: "400 ms", or "auto" (each session its own)."""
    return f"{shift:g} ms" if isinstance(shift, (int, float)) else str(shift)
