"""``steerlab dagger --from RUN --iterations N``: automated DAgger in the simulator, in the foreground.

With ``--queue`` it adds a ``dagger`` job for the server's queue instead (as the Runs page's
button does). See :mod:`server.dagger.loop` and docs/deploy.md.
"""

from __future__ import annotations

import json
import signal
import threading
from dataclasses import asdict
from pathlib import Path
from typing import Any

import click

from robot_agent.sim.views import VIEW_HELP, VIEWS
from server.cli.options import data_dir_option


@click.command()
@click.option("--from", "from_run", default=None, help="the run to start from (trained; exported if it is not).")
@click.option("--resume", "resume_id", default=None, help="continue the chain with this id where it stopped (its own settings).")
@click.option("--iterations", type=click.IntRange(1, 50), default=3, show_default=True)
@click.option("--suite", type=click.Choice(["standard", "quick"]), default="standard", show_default=True,
              help="closed-loop suite measured after every iteration.")
@click.option("--rollouts", type=click.IntRange(1, 100), default=8, show_default=True, help="roll-out episodes per iteration.")
@click.option("--seconds", type=click.FloatRange(1, 3600), default=60.0, show_default=True, help="sim seconds per roll-out.")
@click.option("--worlds", default="", help="comma list of training world presets (default: the suite's kinds).")
@click.option("--beta0", type=click.FloatRange(0, 1), default=0.5, show_default=True, help="expert share in iteration 1.")
@click.option("--decay", type=click.FloatRange(0, 1), default=0.5, show_default=True, help="beta_i = beta0 * decay^(i-1).")
@click.option("--epochs", type=click.IntRange(1, 10000), default=20, show_default=True, help="training epochs per iteration.")
@click.option("--lr", type=float, default=None, help="learning rate (default: the starting run's).")
@click.option("--device", default="auto", show_default=True)
@click.option("--amp", type=click.Choice(["off", "bf16", "fp16", "auto"]), default=None,
              help="retraining precision (default: the starting run's); bf16 retrains an fp32 run about 1.5 to 2x faster "
                   "on CPUs with AVX-512 BF16 or AMX, and far slower on others (--amp auto picks for the CPU).")
@click.option("--backend", type=click.Choice(["onnx", "openvino", "torchscript", "auto"]), default="onnx", show_default=True,
              help="runtime the policy drives with in roll-outs and on the suite (openvino: bf16 on AMX).")
@click.option("--workers", type=click.IntRange(1, 64), default=None, help="episode processes (default: cores, at most 2).")
@click.option("--dataset-rate", "dataset_rate", type=click.FloatRange(0, 1000), default=10.0, show_default=True,
              help="frames per second kept of each roll-out in the aggregated dataset (0: every frame).")
@click.option("--record-suites/--no-record-suites", "record_suites", default=None,
              help="record the suite's episodes as sessions (default: yes, about 6 GB per standard suite; "
                   "with --resume, the chain's own setting unless given).")
@click.option("--expert-view", type=click.Choice(VIEWS), default="full", show_default=True,
              help=f"what the roll-outs' expert perceives, labelling and mixing: {VIEW_HELP} (the suites keep "
                   "the full view).")
@click.option("--prune-datasets/--keep-datasets", "prune_datasets", default=None,
              help="delete each finished iteration's aggregate before building the next, its card kept to rebuild it "
                   "(default: keep; with --resume, the chain's own setting unless given).")
@click.option("--queue", is_flag=True, help="add a job for the server's queue instead of running here.")
@data_dir_option
def dagger(from_run: str | None, resume_id: str | None, iterations: int, suite: str, rollouts: int, seconds: float, worlds: str,
           beta0: float, decay: float,
           epochs: int, lr: float | None, device: str, amp: str | None, backend: str, workers: int | None,
           dataset_rate: float, record_suites: bool | None, expert_view: str, prune_datasets: bool | None, queue: bool,
           data_dir: Path) -> None:
    """Roll out, label with the expert, aggregate, retrain warm-started, measure on the suite; N times."""
    from server.closedloop.runner import default_workers
    from server.dagger.loop import (
        DaggerConfig,
        config_of,
        new_dagger_id,
        run_dagger,
        with_recording,
    )

    if (from_run is None) == (resume_id is None):
        raise click.UsageError("give --from RUN (a new chain) or --resume ID (a stopped one)")
    try:
        if resume_id:
            cfg = with_recording(config_of(data_dir, resume_id), record_suites, prune_datasets)
        else:
            assert from_run is not None
            cfg = DaggerConfig(from_run=from_run, iterations=iterations, suite=suite, rollouts=rollouts, seconds=seconds,
                               worlds=[w for w in worlds.split(",") if w], beta0=beta0, decay=decay, epochs=epochs, lr=lr,
                               device=device, amp=amp, backend=backend, workers=workers or default_workers(),
                               dataset_rate_hz=dataset_rate or None, dagger_id=new_dagger_id(),
                               record_suites=True if record_suites is None else record_suites, expert_view=expert_view,
                               prune_datasets=bool(prune_datasets))
    except FileNotFoundError as exc:
        raise click.ClickException(str(exc)) from None
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None
    if queue:
        from server.catalog import Catalog
        from server.catalog import jobs as J
        from server.settings import DataDir

        job = J.enqueue(Catalog(DataDir(data_dir).ensure().catalog), "dagger", asdict(cfg), cfg.from_run)
        click.echo(json.dumps({"job_id": job.id, "dagger": cfg.dagger_id}))
        return
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}

    def show(ev: dict[str, Any]) -> None:
        if ev["type"] == "phase":
            click.echo(f"[{ev.get('done', 0)}/{ev.get('total', '?')}] iteration {ev['iteration']}: {ev['phase']}"
                       + (f" (beta {ev['beta']:.3f})" if "beta" in ev else "") + (f" {ev['run']}" if ev.get("run") else ""), err=True)
        elif ev["type"] == "iteration":
            click.echo(f"iteration {ev['iteration']}: {ev['run']} {ev['collisions_per_100m']:.2f} collisions per 100 m", err=True)

    try:
        state = run_dagger(cfg, data_dir, progress=show, should_stop=stop.is_set)
    except (FileNotFoundError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    ex = state["expert"]["collisions_per_100m"]
    click.echo(f"expert: {ex['value']:.2f} [{ex['lo']:.2f}, {ex['hi']:.2f}] collisions per 100 m")
    for it in state["iterations"]:
        c = it["point"]["collisions_per_100m"]
        click.echo(f"iteration {it['iteration']}: {it['run']}  {c['value']:.2f} [{c['lo']:.2f}, {c['hi']:.2f}]")
    click.echo(f"report: {data_dir / 'dagger' / state['id'] / 'report.html'}")
