"""``steerlab train``, ``steerlab eval``, ``steerlab report`` and ``steerlab export``.

``train`` runs in the foreground with a progress bar (or, with ``--queue``, adds a job for the
server's queue). It also runs under ``torchrun`` for DistributedDataParallel, e.g.
``torchrun --standalone --nproc_per_node=2 -m server.cli train --dataset D --run-id R``;
then only rank 0 writes files, the catalog and the bar.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import click

from server.cli.figures import copy_figures, figures_options, prepare_figures_dir
from server.cli.options import data_dir_option
from server.cli.progress import Progress, fmt_duration
from server.settings import DataDir



class Bar:
    """One status line: epoch, step, a bar over all steps, loss, samples/s and ETA."""

    def __init__(self, stream: Any = None) -> None:
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.total = 1
        self.last = 0.0

    def __call__(self, ev: dict[str, Any]) -> None:
        t = ev["type"]
        if t == "start":
            self.total = max(ev["epochs"] * ev["steps_per_epoch"], 1)
            self.epochs = ev["epochs"]
            click.echo(f"training {ev['params']:,} params on {ev['name']} ({ev['amp']}, world {ev['world_size']}); "
                       f"{ev['steps_per_epoch']} steps/epoch", err=True)
        elif t == "step" and self.tty and time.monotonic() - self.last > 0.2:
            self.last = time.monotonic()
            frac = min(ev["step"] / self.total, 1.0)
            bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
            self.stream.write(f"\repoch {ev['epoch'] + 1}/{self.epochs} [{bar}] {100 * frac:5.1f}% loss {ev['loss']:.4f} "
                              f"{ev['samples_per_s']:6.1f} samples/s ETA {fmt_duration(ev['eta_s'])} ")
            self.stream.flush()
        elif t == "epoch":
            gates = f" gates rgb {ev['gates'][0]:.3f} depth {ev['gates'][1]:.3f}" if ev.get("gates") else ""
            star = " *" if ev["best"] else ""
            click.echo(("\r" if self.tty else "") + f"epoch {ev['epoch'] + 1}: train {ev['train_loss']:.5f} val {ev['val_loss']:.5f}"
                       f"{gates} data {100 * ev['data_fraction']:.1f}% of step time ETA {fmt_duration(ev['eta_s'])}{star}" + " " * 10, err=True)
        elif t == "end":
            click.echo(("\n" if self.tty else "") + f"{ev['status']}: best val {ev['best_val_loss']} at epoch {ev['best_epoch'] + 1}", err=True)


@click.command()
@click.option("--dataset", "dataset_id", help="dataset id (folder under <data-dir>/datasets).")
@click.option("--model", type=click.Choice(["netconemb", "netgated"]), default="netconemb", show_default=True)
@click.option("--preset", type=click.Choice(["paper", "tiny"]), default="paper", show_default=True,
              help="paper = full size; tiny = narrow layers for smoke tests.")
@click.option("--epochs", type=int, default=200, show_default=True)
@click.option("--lr", type=float, default=1e-4, show_default=True, help="Adam learning rate.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--patience", type=int, default=0, show_default=True, help="early stopping patience in epochs (0 = off).")
@click.option("--device", default="auto", show_default=True, help="auto | cpu | cuda | cuda:N")
@click.option("--amp", type=click.Choice(["auto", "bf16", "fp16", "off"]), default="off", show_default=True,
              help="training precision: off = fp32 (what reproducing the paper uses); bf16 / fp16 autocast (fp16 with a "
                   "gradient scaler) or auto (the device's fast type) only when asked. The run's config and card record it.")
@click.option("--num-workers", type=int, default=0, show_default=True, help="DataLoader prefetch processes.")
@click.option("--augment", default="", metavar="NAMES",
              help="training-time augmentation, a comma list: mirror (flip left-right, negate the label), photometric "
                   "(colour gain and offset). None by default; see docs/learning.md.")
@click.option("--run-id", help="name of the run (default: <model>-<time>-<hex>); required under torchrun.")
@click.option("--resume", "resume_id", help="continue an existing run from its last checkpoint.")
@click.option("--init-from", "init_from", default="",
              help="warm start: a run id (its best checkpoint) or a checkpoint file whose weights start training.")
@click.option("--then", "then", default="", help="comma list of steps after training: eval,report,export")
@click.option("--queue", "queue", is_flag=True, help="add a job for the server's queue instead of training here.")
@data_dir_option
def train(dataset_id: str | None, model: str, preset: str, epochs: int, lr: float, seed: int, patience: int, device: str, amp: str,
          num_workers: int, augment: str, run_id: str | None, resume_id: str | None, init_from: str, then: str, queue: bool,
          data_dir: Path) -> None:
    """Train NetConEmb or NetGated on a built dataset (Huber loss, Adam, batches 10/5/5)."""
    from server.catalog import Catalog
    from server.catalog import jobs as J
    from server.catalog import runs as R
    from server.learn import service

    paths = DataDir(data_dir)
    after = [s for s in then.split(",") if s]
    if any(s not in ("eval", "report", "export") for s in after):
        raise click.BadParameter("steps are eval, report, export", param_hint="--then")
    rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    catalog = Catalog(paths.ensure().catalog) if rank == 0 else None
    if resume_id:
        run_id = resume_id
        if not (service.run_dir(paths, run_id) / "config.json").exists():
            raise click.ClickException(f"no run {run_id!r} in {paths.runs}")
    else:
        if not dataset_id:
            raise click.UsageError("--dataset is required (or --resume RUN)")
        if world > 1 and not run_id:
            raise click.UsageError("under torchrun, name the run with --run-id so that all ranks agree")
        run_id = run_id or service.new_run_id(model)
        cfg = dict(model=model, preset=preset, epochs=epochs, lr=lr, seed=seed, patience=patience, device=device, amp=amp,
                   num_workers=num_workers, init_from=_checkpoint_of(paths, init_from) if init_from else "",
                   augment=[a.strip() for a in augment.split(",") if a.strip()])
        if catalog is not None:  # rank 0 alone writes the catalog
            try:
                from server.learn.data import open_dataset

                open_dataset(service.dataset_dir(paths, dataset_id))  # a dataset missing its files: one line, no run made
                service.create_run(catalog, paths, dataset_id, run_id, **cfg)
            except (FileNotFoundError, ValueError, FileExistsError) as exc:
                raise click.ClickException(str(exc)) from None
    if queue:
        if catalog is None:
            raise click.UsageError("--queue adds the job from one process, not from every rank under torchrun")
        job = J.enqueue(catalog, "train", {"run_id": run_id, "after": after}, run_id)
        R.update_run(catalog, run_id, status="queued")
        click.echo(json.dumps({"run_id": run_id, "job_id": job.id}))
        return
    if world > 1:
        _wait_for_config(service.run_dir(paths, run_id) / "config.json")
    from server.learn import worker

    # The worker does the same as a queued job, here in the foreground with a bar on stderr.
    from server.learn.config import TrainConfig
    from server.learn.train import CheckpointWriteError
    from server.learn.train import train as run_training

    folder = service.run_dir(paths, run_id)
    tcfg = TrainConfig.from_dict(json.loads((folder / "config.json").read_text()))
    if catalog is not None:
        R.update_run(catalog, run_id, status="training")
    stop = threading.Event()
    previous = _install_stop_handlers(stop)
    try:
        summary = run_training(tcfg, folder, resume=True, on_event=Bar() if rank == 0 else None, should_stop=stop.is_set)
    except Exception as exc:
        if catalog is not None:
            R.update_run(catalog, run_id, status="failed", note=f"{type(exc).__name__}: {exc}")
        if isinstance(exc, (FileNotFoundError, CheckpointWriteError)):  # lost dataset files, a full disk: the message names the fix
            raise click.ClickException(str(exc)) from None
        raise
    finally:
        _restore_handlers(previous)
    if catalog is None:
        return
    if summary["status"] == "cancelled":
        click.echo(f"stopped; continue with: steerlab train --resume {run_id}", err=True)
    R.update_run(catalog, run_id, status=worker.STATUS_OF[summary["status"]], epochs_done=summary["epochs_done"],
                 best_val_loss=summary["best_val_loss"], best_epoch=summary["best_epoch"])
    for step in after:
        if step == "eval":
            worker.do_eval(catalog, paths, run_id, {})
        elif step == "report":
            worker.do_report(paths, run_id, catalog)
        else:
            worker.do_export(paths, run_id, catalog)
    click.echo(run_id)


def _checkpoint_of(paths: DataDir, ref: str) -> str:
    """``--init-from``: a checkpoint file, or a run id meaning that run's best checkpoint."""
    if Path(ref).is_file():
        return str(Path(ref).resolve())
    from server.learn import service

    for name in ("best.pt", "last.pt"):
        try:
            p = service.run_dir(paths, ref) / name
        except ValueError:
            break
        if p.exists():
            return str(p)
    raise click.BadParameter(f"{ref!r} is neither a checkpoint file nor a run with one", param_hint="--init-from")


def _install_stop_handlers(stop: threading.Event) -> dict[int, Any]:
    """Ctrl-C / SIGTERM stop training after the current step with a resumable checkpoint."""
    previous: dict[int, Any] = {}
    if threading.current_thread() is not threading.main_thread():
        return previous
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda *_: stop.set())
    return previous


def _restore_handlers(previous: dict[int, Any]) -> None:
    for sig, handler in previous.items():
        signal.signal(sig, handler)


def _wait_for_config(path: Path, timeout: float = 60.0) -> None:
    """Ranks > 0 under torchrun wait (bounded) for rank 0 to have created the run folder."""
    deadline = time.monotonic() + timeout
    while not path.exists():
        if time.monotonic() > deadline:
            raise click.ClickException(f"{path} did not appear")
        time.sleep(0.05)


@click.command("eval")
@click.argument("run_ids", nargs=-1, required=True)
@click.option("--device", default="auto", show_default=True)
@click.option("--amp", type=click.Choice(["off", "bf16", "fp16", "auto"]), default="off", show_default=True,
              help="precision of Tables 2 and 3: off = fp32 from the checkpoint's weights (TF32 off on CUDA); bf16 / fp16 / auto autocast.")
@click.option("--timing-amp", type=click.Choice(["off", "bf16", "fp16", "auto"]), default="off", show_default=True,
              help="precision the inference time is measured in (named in Table 2).")
@click.option("--timing-runs", type=click.IntRange(1, 100_000), default=100, show_default=True,
              help="timed batch-5 inferences after warm-up (mean and median reported).")
@click.option("--warmup", type=click.IntRange(0, 10_000), default=10, show_default=True, help="untimed inferences before timing.")
@click.option("--ablation-space", type=click.Choice(["normalized", "raw", "all"]), default="normalized", show_default=True,
              help="Table 3: zero the missing modality in normalized input space (= the train-split mean), in raw space "
                   "(black image, depth 0 = invalid), or both (all).")
@click.option("--json", "as_json", is_flag=True, help="print metrics.json instead of tables.")
@click.option("--closed-loop", is_flag=True, help="drive the exported models in held-out sim worlds instead (RUN... may be several).")
@click.option("--episodes", type=click.IntRange(1, 1000), default=5, show_default=True, help="closed loop: episodes per model.")
@click.option("--seconds", type=click.FloatRange(1, 3600), default=60.0, show_default=True, help="closed loop: sim seconds per episode.")
@click.option("--worlds", default="", help="closed loop: comma list of sim presets (default: the training worlds).")
@click.option("--suite", type=click.Choice(["standard", "quick"]), default=None,
              help="closed loop: a named, versioned suite of held-out episodes (overrides --episodes/--seconds/--worlds).")
@click.option("--workers", type=click.IntRange(1, 64), default=None, help="closed loop: episode processes (default: cores, at most 2).")
@click.option("--no-record", is_flag=True, help="closed loop: do not record the episodes as sessions.")
@click.option("--backend", type=click.Choice(["onnx", "openvino", "torchscript", "auto"]), default="onnx", show_default=True,
              help="closed loop: runtime the learned drivers run on (openvino: the export's model.onnx in bf16 on AMX; "
                   "auto: the model card's).")
@click.option("--on", "on_dataset", default=None,
              help="score RUN on another dataset (an id or a folder), normalized as RUN was trained; writes "
                   "runs/RUN/scored_on/<dataset>.json and leaves RUN's own metrics alone.")
@click.option("--split", "on_split", type=click.Choice(["all", "train", "val", "test"]), default="all", show_default=True,
              help="with --on: the frames of that dataset to score.")
@figures_options("closed loop: also write the report's figures here (rates with 95% intervals, steering levels, every episode).")
@data_dir_option
def eval_(run_ids: tuple[str, ...], device: str, amp: str, timing_amp: str, timing_runs: int, warmup: int, ablation_space: str,
          as_json: bool, closed_loop: bool, episodes: int, seconds: float, worlds: str, suite: str | None, workers: int | None,
          no_record: bool, backend: str, on_dataset: str | None, on_split: str, figures_dir: Path | None, formats: tuple[str, ...],
          data_dir: Path) -> None:
    """Evaluate a run on its test split (paper Tables 2 and 3), or closed-loop in the simulator.

    With --on DATASET, score it on another dataset's frames instead (e.g. sessions of held-out
    worlds), overall and per world kind.

    Also the way to rescore a run evaluated by an older steerlab: it rewrites metrics.json,
    metrics.csv, predictions.npz, the catalog's numbers, and report.html and the model card where
    they exist. Closed loop, RUN may be `expert` alone to drive only the reference.
    """
    if closed_loop:
        from server.cli.closedloop import closed_loop_cli

        closed_loop_cli([r for r in run_ids if r != "expert"], data_dir, episodes=episodes, seconds=seconds, worlds=worlds,
                        as_json=as_json, suite=suite, workers=workers, record=not no_record, figures_dir=figures_dir,
                        formats=formats, backend=backend)
        return
    if figures_dir is not None:
        raise click.UsageError("--figures goes with --closed-loop; the test split's figures come with: steerlab report RUN --figures DIR")
    if len(run_ids) != 1:
        raise click.UsageError("offline evaluation takes one RUN; use --closed-loop to compare several")
    if on_dataset is not None:
        _score_on(run_ids[0], on_dataset, on_split, device, as_json, data_dir)
        return
    spaces = ["normalized", "raw"] if ablation_space == "all" else [ablation_space]
    _evaluate(run_ids[0], {"device": device, "amp": amp, "timing_amp": timing_amp, "timing_runs": timing_runs, "warmup": warmup,
                           "ablation_spaces": spaces}, as_json, data_dir)


def _evaluate(run_id: str, args: dict[str, Any], as_json: bool, data_dir: Path) -> None:
    from server.catalog import Catalog
    from server.catalog import runs as R
    from server.learn import service, worker
    from server.learn.report import run_tables

    paths = DataDir(data_dir)
    folder = run_folder(paths, run_id)
    with Progress(f"evaluating {run_id}", 0, "frames") as bar:
        try:
            m = worker.evaluate_and_refresh(folder, args, on_phase=lambda ph: bar.set_note(ph.split(",")[0]),
                                            on_frames=lambda done, total: bar.update(done, total))
        except (FileNotFoundError, ValueError) as exc:
            raise click.ClickException(str(exc)) from None
    catalog = Catalog(paths.catalog)
    try:
        if R.get_run(catalog, run_id) is not None:  # a run folder copied in without its catalog row is evaluated all the same
            R.update_run(catalog, run_id, status="evaluated", metrics=service.metrics_summary(m))
    finally:
        catalog.close()
    b = m["modes"]["both"]
    summary = (f"evaluated {run_id}: test MAE {b['mae']:.4g} rad/s, RMSE {b['rmse']:.4g} rad/s on {m['dataset']['test_n']} frames "
               f"in {bar.elapsed():.1f} s; wrote {folder / 'metrics.json'} and metrics.csv")
    if as_json:
        click.echo(json.dumps(m, indent=2))
        bar.finish(summary)
        return
    t = run_tables(m)
    for table in (t["table2"], t["table3"]):
        click.echo(" | ".join(table["headers"]))
        for r in table["rows"]:
            click.echo(" | ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in r))
        click.echo("")
    for note in t["notes"] + [f"{k}: {v}" for k, v in t["ablation_notes"].items()]:
        click.echo(note)
    bar.finish(summary)


def _score_on(run_id: str, dataset: str, split: str, device: str, as_json: bool, data_dir: Path) -> None:
    """``steerlab eval RUN --on DATASET``: see :mod:`server.learn.score_on`."""
    from server.learn.score_on import score_on

    paths = DataDir(data_dir)
    folder = run_folder(paths, run_id)
    ds_path = Path(dataset) if Path(dataset).is_dir() else paths.datasets / dataset
    if "/" not in dataset and not ds_path.is_dir():
        raise click.ClickException(f"no dataset {dataset!r} in {paths.datasets}; `steerlab dataset list` shows them")
    if not (ds_path / "card.json").exists():
        raise click.ClickException(f"{ds_path} is not a dataset folder (it has no card.json)")
    with Progress(f"scoring {run_id} on {ds_path.name}", 0, "frames") as bar:
        try:
            r = score_on(folder, ds_path, split=split, device=device, on_frames=lambda done, total: bar.update(done, total))
        except (FileNotFoundError, ValueError, KeyError) as exc:
            raise click.ClickException(str(exc)) from None
        if as_json:
            click.echo(json.dumps(r, indent=2))
        else:
            click.echo("frames | MAE | RMSE | MedAE (x10^3 rad/s) | VS (R^2) | on the right level")
            for name, sc in [("all", r["scores"]), *r["by_world"].items()]:
                click.echo(f"{name}: {sc['n']} | {1e3 * sc['mae']:.2f} | {1e3 * sc['rmse']:.2f} | {1e3 * sc['medae']:.2f} | "
                           f"{sc['vs_r2']:.3f} | {100 * sc['quantized_accuracy']:.1f} %")
        bar.finish(f"scored {run_id} ({r['precision']}) on {r['dataset']['frames']} frames of {r['dataset']['id']}; "
                   f"wrote {folder / 'scored_on' / (r['dataset']['id'] + '.json')}")


def run_folder(paths: DataDir, run_id: str) -> Path:
    """The run's folder; a one-line error naming where runs are and how to list them otherwise."""
    from server.learn import service

    try:
        folder = service.run_dir(paths, run_id)
    except ValueError as exc:
        raise click.ClickException(f"{exc}: a run id is a folder name under {paths.runs}") from None
    if not (folder / "config.json").exists() and not (folder / "best.pt").exists():
        known = sorted(p.name for p in paths.runs.iterdir() if p.is_dir()) if paths.runs.is_dir() else []
        hint = f"known runs: {', '.join(known[:5])}{' ...' if len(known) > 5 else ''}" if known else "train one with: steerlab train"
        raise click.ClickException(f"no run {run_id!r} in {paths.runs}; {hint} (the Runs page lists them too)")
    return folder


@click.command()
@click.argument("run_ids", nargs=-1, required=True)
@click.option("--compare", is_flag=True, help="one report with the runs side by side (Tables 2 and 3, overlaid figures).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), help="folder for the comparison (default <data>/runs/).")
@figures_options("also copy the paper figures here (one subfolder per run when several).")
@data_dir_option
def report(run_ids: tuple[str, ...], compare: bool, out: Path | None, figures_dir: Path | None, formats: tuple[str, ...],
           data_dir: Path) -> None:
    """Write a self-contained HTML report per run (or one comparison with --compare), with its
    figures as SVG, PDF and 300 dpi PNG."""
    from server.learn import report as rep

    paths = DataDir(data_dir)
    folders = [run_folder(paths, r) for r in run_ids]
    if figures_dir:
        prepare_figures_dir(figures_dir)
    written: list[Path] = []
    with Progress("reports", 1 if compare else len(folders), "runs" if not compare else "comparisons") as bar:
        if compare:
            res = rep.compare(folders, out or paths.runs, name="compare-" + "-vs-".join(run_ids) if len(run_ids) <= 3 else "compare")
            if figures_dir:
                written += copy_figures(Path(res["figures_dir"]), figures_dir, formats)
            bar.advance(note=Path(res["html"]).name)
            click.echo(res["html"])
        else:
            for f in folders:
                html = rep.write_report(f)
                if figures_dir:
                    written += copy_figures(f / "plots", figures_dir / f.name if len(folders) > 1 else figures_dir, formats)
                bar.advance(note=f.name)
                click.echo(html)
        where = f"; {len(written)} figure files in {figures_dir}" if figures_dir else ""
        what = f"a comparison of {len(folders)} runs" if compare else f"{len(folders)} report(s)"
        bar.finish(f"wrote {what} in {bar.elapsed():.1f} s{where}")


@click.command()
@click.argument("run_id")
@data_dir_option
def export(run_id: str, data_dir: Path) -> None:
    """Export a run's best checkpoint to TorchScript and ONNX (normalization inside) with a model card."""
    from server.learn import service
    from server.learn.model_export import export_run

    card = export_run(service.run_dir(DataDir(data_dir), run_id))
    click.echo(json.dumps({"files": card["interface"]["files"], "parity": card["parity"]}, indent=2))
