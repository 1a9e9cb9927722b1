"""``steerlab closedloop RUN...``: drive exported models in held-out sim worlds, the expert as reference.

``steerlab eval RUN... --closed-loop`` is the same evaluation with the common options; this
command has them all. Progress is a line on stderr (episodes done, rate, ETA). ``--figures DIR`` also
copies the report's figures (SVG, PDF, 300 dpi PNG, or ``--format``) into DIR. The episodes and the report are
:func:`server.closedloop.runner.run_closed_loop`; the deploy page runs the same as a job of the
server's queue (:mod:`server.closedloop.worker`), and so does ``--queue``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

import click

from robot_agent.sim.views import VIEWS
from server.cli.figures import copy_figures, figures_options, prepare_figures_dir
from server.cli.options import data_dir_option
from server.cli.progress import Progress
from server.closedloop.episodes import RATE_HZ
from server.closedloop.suite import HELD_OUT_SEED0


def _bar() -> tuple[Progress, Callable[[dict[str, Any]], None]]:
    """A progress line over all episodes on stderr, and the callback that moves it."""
    bar = Progress("episodes", 0, "episodes")

    def progress(ev: dict[str, Any]) -> None:
        if ev["type"] == "start":
            bar.update(0, ev["total"], note=f"{len(ev['drivers'])} driver(s), {ev['seconds']:g} s of sim time each")
        elif ev["type"] == "episode":
            bar.update(ev["done"], note=f"{ev['driver']} {ev['preset']}#{ev['seed']}: {ev['driving_collisions']} collision(s)")

    return bar, progress


FIGURES_HELP = ("also write the report's figures here (rates with 95% intervals, steering levels, every episode), "
                "created if missing.")


def closed_loop_cli(run_ids: list[str], data_dir: Path, *, episodes: int = 5, seconds: float = 60.0, worlds: str = "",
                    as_json: bool = False, figures_dir: Path | None = None, formats: tuple[str, ...] = ("svg", "pdf", "png"),
                    **options: Any) -> dict[str, Any]:
    """Run the evaluation with a progress bar, then print the rates with their intervals and which
    drivers differ from the expert (or the whole summary as JSON). ``workers`` None: the cores, at most 2.
    With ``figures_dir`` the report's figures are also copied there in ``formats`` and their paths
    printed (under ``figure_files`` with ``--json``); the folder is checked before any episode runs."""
    from server.closedloop.report import summary_lines
    from server.closedloop.results import FIGURES_DIR
    from server.closedloop.runner import default_workers, run_closed_loop

    if figures_dir is not None:
        prepare_figures_dir(figures_dir)
    if options.get("workers") is None:
        options["workers"] = default_workers()
    bar, progress = _bar()
    with bar:
        try:
            summary = run_closed_loop(run_ids, episodes, seconds, data_dir=data_dir,
                                      worlds=[w for w in worlds.split(",") if w] or None,
                                      progress=progress, **options)
        except (FileNotFoundError, ValueError) as exc:
            raise click.ClickException(str(exc)) from None
        written = [] if figures_dir is None else copy_figures(Path(summary["report"]).parent / FIGURES_DIR, figures_dir, formats)
        if as_json:
            click.echo(json.dumps({**summary, **({"figure_files": [str(p) for p in written]} if figures_dir else {})}, indent=2,
                                  default=lambda _: None))
        else:
            for line in summary_lines(summary):
                click.echo(line)
            click.echo(f"report: {summary['report']}")
            for p in written:
                click.echo(f"figure: {p}")
        n = sum(len(d["episodes"]) for d in summary["drivers"].values())
        where = f"; {len(written)} figure files in {figures_dir}" if figures_dir is not None else ""
        bar.finish(f"drove {n} episodes ({len(summary['drivers'])} driver(s)) in {bar.elapsed():.1f} s; report {summary['report']}{where}")
    return summary


def queue_closed_loop(data_dir: Path, args: dict[str, Any]) -> int:
    """Add a ``closedloop`` job with ``args`` (:mod:`server.closedloop.worker`'s) to the catalog's
    queue; return its id, which `steerlab jobs list` shows."""
    from server.catalog import Catalog
    from server.catalog import jobs as J
    from server.closedloop.worker import KIND
    from server.settings import DataDir

    catalog = Catalog(DataDir(data_dir).ensure().catalog)
    try:
        job = J.enqueue(catalog, KIND, args, (args["run_ids"] or [None])[0])
    finally:
        catalog.close()
    click.echo(f"queued job {job.id} ({KIND}: {', '.join(args['run_ids']) or 'the expert'}"
               f"{', suite ' + args['suite'] if args['suite'] else ''}); `steerlab jobs list` shows the queue", err=True)
    return job.id


@click.command("closedloop")
@click.argument("run_ids", nargs=-1)
@click.option("--episodes", type=click.IntRange(1, 1000), default=5, show_default=True, help="episodes per model.")
@click.option("--seconds", type=click.FloatRange(1, 3600), default=60.0, show_default=True, help="sim seconds per episode.")
@click.option("--worlds", default="", help="comma list of sim presets (default: the training worlds).")
@click.option("--seed0", type=int, default=HELD_OUT_SEED0, show_default=True, help="first evaluation seed.")
@click.option("--backend", type=click.Choice(["onnx", "openvino", "torchscript", "auto"]), default="onnx", show_default=True,
              help="runtime the learned drivers run on (openvino: the export's model.onnx in bf16 on AMX; auto: the model card's).")
@click.option("--rate", "rate_hz", type=click.FloatRange(1, 90), default=RATE_HZ, show_default=True,
              help="agent loop rate in Hz (sim time).")
@click.option("--no-expert", is_flag=True, help="leave out the expert's reference episodes.")
@click.option("--expert-view", "expert_views", multiple=True, type=click.Choice([v for v in VIEWS if v != "full"]),
              help="also drive the episodes with an expert that sees only this view, as driver expert-<view> "
                   "(repeatable): the teachers of one-frame policies, measured like them.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="output folder [default: <data-dir>/closedloop/<timestamp>].")
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON.")
@click.option("--suite", type=click.Choice(["standard", "quick"]), default=None,
              help="a named, versioned suite of held-out episodes (overrides --episodes/--seconds/--worlds/--seed0/--rate).")
@click.option("--workers", type=click.IntRange(1, 64), default=None, help="episode processes [default: the cores, at most 2].")
@click.option("--no-record", is_flag=True, help="do not record the episodes as sessions.")
@click.option("--queue", is_flag=True,
              help="add a job for the server's queue instead of running here (results in <data-dir>/closedloop/job-<id>/).")
@figures_options(FIGURES_HELP)
@data_dir_option
def closedloop(run_ids: tuple[str, ...], episodes: int, seconds: float, worlds: str, seed0: int, backend: str,
               rate_hz: float, no_expert: bool, expert_views: tuple[str, ...], out: Path | None, as_json: bool, suite: str | None, workers: int | None,
               no_record: bool, queue: bool, figures_dir: Path | None, formats: tuple[str, ...], data_dir: Path) -> None:
    """Evaluate exported models closed-loop in held-out sim worlds (summary.json, report.html).

    No RUN (or `expert`): the expert alone, e.g. `steerlab closedloop --suite quick`.
    With --queue the server's queue runs it, after the jobs before it (a training that exports the
    model, say): the models are looked for when the job starts.
    """
    if queue:
        if out is not None or as_json or figures_dir is not None:
            raise click.UsageError("--queue writes to <data-dir>/closedloop/job-<id>/: leave out --out, --json and --figures-dir")
        args = {"run_ids": [r for r in run_ids if r != "expert"], "episodes": episodes, "seconds": seconds,
                "worlds": [w for w in worlds.split(",") if w], "seed0": seed0, "rate_hz": rate_hz, "suite": suite,
                "backend": backend, "expert": not no_expert, "workers": workers, "record": not no_record,
                "expert_views": list(expert_views)}
        click.echo(str(queue_closed_loop(data_dir, args)))
        return
    closed_loop_cli([r for r in run_ids if r != "expert"], data_dir, episodes=episodes, seconds=seconds, worlds=worlds,
                    as_json=as_json, seed0=seed0, backend=backend, rate_hz=rate_hz, expert=not no_expert,
                    expert_views=expert_views, out=out,
                    suite=suite, workers=workers, record=not no_record, figures_dir=figures_dir, formats=formats)
