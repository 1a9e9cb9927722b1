"""Automated DAgger in the simulator: roll out, label with the expert, aggregate, retrain, measure.

``run_dagger(DaggerConfig(from_run=R, iterations=N), data_dir)``; the CLI is ``steerlab dagger``
and the server runs it as the job kind ``dagger`` (:mod:`server.dagger.worker`).

Iteration 0 measures the starting run and the expert on the closed-loop suite. Each iteration
i = 1..N then does five things, every product an ordinary steerlab object:

1. **roll out** the current policy in the *training* worlds: the suite's world kinds with seeds
   from :data:`ROLLOUT_SEED0` (below the suites' held-out seeds), ``rollouts`` episodes of
   ``seconds``, with β-mixing: per 1 s segment the expert drives with probability
   β_i = ``beta0`` x ``decay`` ** (i - 1) (0.5, 0.25, 0.125... by default), else the policy;
   the safety operator's take-overs apply as in the suite;
2. **record** them as sessions (metadata: ``dagger``, ``iteration``, ``beta``, ``from_run``);
   every frame carries the expert's action for that capture, whoever drove;
3. **aggregate**: a dataset labelled with the expert's action (``label="expert"``) over the
   starting run's own sessions and every roll-out so far, at most ``dataset_rate_hz`` frames per
   second of each session (10 by default: every third frame of a 30 Hz roll-out);
4. **retrain** a run warm-started from the previous iteration's best checkpoint
   (``init_from``), then export it;
5. **measure** it on the suite (the expert's figures from iteration 0 stand: the suite is
   deterministic, so the expert drives the same episodes the same way).

A chain resumes where it stopped when run again with the same ``dagger_id`` (``steerlab dagger
--resume ID``; the server requeues a job cut off by a restart with the same id): finished
iterations stand, a half-done one keeps its recorded roll-outs, its dataset and its training's
``last.pt``. The lineage goes to ``<data>/dagger/<id>/dagger.json`` (every iteration: run, dataset,
sessions, β, suite figures) and to each new run's ``lineage.json``; ``runs/<id>/dagger.json``
holds the curve so far, which the run's page and report draw.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from robot_agent.sim.views import VIEWS as EXPERT_VIEWS
from server.closedloop.suite import TRAINING_SEED_MAX, get_suite

if TYPE_CHECKING:
    from server.catalog import Catalog
    from server.settings import DataDir

ROLLOUT_SEED0 = 500
"""Roll-out seeds count up from here (recording sessions by hand usually use small seeds)."""
ROLLOUT_MODES = ["teleop", "autopilot"]
"""Frames kept from roll-outs: the expert's and the policy's (with expert labels both are right); not the stop frames."""

Progress = Callable[[dict[str, Any]], None]
AMP_CHOICES = (None, "off", "bf16", "fp16", "auto")
"""Retraining precisions (None: the starting run's)."""
POLICY_BACKENDS = ("onnx", "openvino", "torchscript", "auto")
"""Runtimes a chain's policy can drive with (robot_agent.autopilot.load_model)."""


@dataclass
class DaggerConfig:
    """What one DAgger chain does; stored in its ``dagger.json``."""

    from_run: str
    iterations: int = 3
    suite: str = "standard"
    rollouts: int = 8
    seconds: float = 60.0
    worlds: list[str] = field(default_factory=list)  # default: the suite's world kinds
    beta0: float = 0.5
    decay: float = 0.5
    epochs: int = 20
    lr: float | None = None  # default: the starting run's
    device: str = "auto"
    amp: str | None = None
    """The retraining's precision (``off``, ``bf16``, ``fp16``, ``auto``, as ``steerlab train --amp``);
    None: the starting run's. A chain from an fp32 reproduction run may retrain in bf16, about
    1.5x the fp32 samples/s for NetGated on a 2-core CPU with AMX, and far slower than fp32 on a
    CPU without bf16 arithmetic (docs/benchmarks.md, "Training"): its
    numbers are the closed-loop suite's, not the paper's tables."""
    backend: str = "onnx"
    """The runtime the policy drives with, in roll-outs and on the suite (``onnx``: ONNX Runtime
    fp32; ``openvino``: the export's ``model.onnx`` in bf16; ``torchscript``; ``auto``: what the
    model card names). One chain keeps one backend, so its curve compares like with like."""
    workers: int = 1
    seed: int = 0
    dagger_id: str = ""
    dataset_rate_hz: float | None = 10.0
    """Frames per second kept of each roll-out in the aggregated dataset (None: all). Roll-outs run
    at the suite's 30 Hz; keeping every third frame gives the paper's 10 frames/s and a third of
    the near-duplicate frames to retrain on, each iteration (docs/deploy.md)."""
    record_suites: bool = True
    """Record the suite's episodes as sessions (about 6 GB per standard suite and driver: 32
    episodes of 100 s at 30 Hz). Off, a suite's figures and report are the same and only its
    sessions are missing; roll-outs are always recorded, as they are the training data."""
    expert_view: str = "full"
    """What the roll-outs' expert perceives (``full`` or ``camera``, robot_agent.sim.expert): it labels
    every roll-out frame and drives the β-mixed segments. The suites keep the full-view expert, so
    every point of the curve is measured against the same reference."""
    prune_datasets: bool = False
    """Before aggregating iteration i, delete iteration i-1's aggregate (its run, trained and measured,
    stays), keeping its card in ``<data>/dagger/<id>/datasets/``: ``steerlab dataset build
    --from-card`` rebuilds it from the recordings, bit for bit. The disk then holds one aggregate
    at a time instead of one per iteration (each is several GB, growing with the iterations)."""

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.rollouts < 1 or self.seconds <= 0 or self.epochs < 1:
            raise ValueError("iterations, rollouts and epochs must be >= 1 and seconds > 0")
        if not (0.0 <= self.beta0 <= 1.0 and 0.0 <= self.decay <= 1.0):
            raise ValueError("beta0 and decay must be in [0, 1]")
        get_suite(self.suite)
        if self.amp not in AMP_CHOICES:
            raise ValueError(f"amp must be one of {AMP_CHOICES}, not {self.amp!r}")
        if self.dataset_rate_hz is not None and not self.dataset_rate_hz > 0:
            raise ValueError(f"dataset_rate_hz must be > 0 or None, not {self.dataset_rate_hz!r}")
        if self.backend not in POLICY_BACKENDS:
            raise ValueError(f"backend must be one of {POLICY_BACKENDS}, not {self.backend!r}")
        if self.expert_view not in EXPERT_VIEWS:
            raise ValueError(f"expert_view must be one of {EXPERT_VIEWS}, not {self.expert_view!r}")
        last_seed = ROLLOUT_SEED0 + self.iterations * self.rollouts - 1
        if last_seed > TRAINING_SEED_MAX:
            raise ValueError(f"{self.iterations} x {self.rollouts} roll-outs need seeds up to {last_seed}, past the "
                             f"training range (<= {TRAINING_SEED_MAX})")

    def beta(self, iteration: int) -> float:
        """β for ``iteration`` (1-based): the expert's share of the roll-out's segments."""
        return self.beta0 * self.decay ** (iteration - 1)

    def rollout_pairs(self, iteration: int, worlds: list[str]) -> list[tuple[str, int]]:
        """The (world, seed) pairs of an iteration's roll-outs: distinct across iterations, all training seeds."""
        base = ROLLOUT_SEED0 + (iteration - 1) * self.rollouts
        return [(worlds[k % len(worlds)], base + k) for k in range(self.rollouts)]


def new_dagger_id() -> str:
    """A fresh chain id; given to a job when it is queued, so that a requeued job resumes the same chain."""
    import os

    return f"dagger-{time.strftime('%Y%m%d-%H%M%S')}-{os.urandom(2).hex()}"


def config_of(data_dir: str | Path, dagger_id: str) -> DaggerConfig:
    """The config a chain was started with (to resume it)."""
    path = Path(data_dir) / "dagger" / dagger_id / "dagger.json"
    if "/" in dagger_id or not path.exists():
        raise FileNotFoundError(f"no DAgger chain {dagger_id!r} in {Path(data_dir) / 'dagger'}")
    stored = json.loads(path.read_text())["config"]
    stored.setdefault("dataset_rate_hz", None)  # chains from before the rate cap aggregated every frame
    return DaggerConfig(**stored)


def with_recording(cfg: DaggerConfig, record_suites: bool | None, prune_datasets: bool | None = None) -> DaggerConfig:
    """``cfg`` with ``record_suites`` and ``prune_datasets`` changed where given: the settings a
    resumed chain may change, as neither changes a figure (they decide only what stays on disk)."""
    if record_suites is not None:
        cfg = replace(cfg, record_suites=record_suites)
    return cfg if prune_datasets is None else replace(cfg, prune_datasets=prune_datasets)


def _prune_previous(paths: DataDir, catalog: Catalog, state: dict[str, Any], out: Path, emit: Progress) -> None:
    """Delete the last finished iteration's aggregate, its card kept in ``out/datasets/`` (see
    :attr:`DaggerConfig.prune_datasets`). The starting run's own dataset is never touched; an
    aggregate already gone (deleted by hand) is passed over."""
    from server.catalog import datasets as D
    from server.datasets.delete import DatasetNotFound, delete_dataset

    last = state["iterations"][-1] if state["iterations"] else {}
    ds_id = last.get("dataset")
    row = D.get(catalog, ds_id) if last.get("iteration") and isinstance(ds_id, str) else None
    if row is None:
        return
    card = paths.root / row.path / "card.json"
    if card.exists():
        (out / "datasets").mkdir(exist_ok=True)
        (out / "datasets" / f"{ds_id}.card.json").write_bytes(card.read_bytes())
    try:
        gone = delete_dataset(paths, catalog, row.id, force=True)
    except DatasetNotFound:
        return
    last["dataset_pruned"] = True
    emit({"type": "pruned", "dataset": ds_id, "bytes": gone.bytes, "iteration": last["iteration"]})


def _curve_point(iteration: int, run_id: str, summary: dict[str, Any], beta: float | None) -> dict[str, Any]:
    d = summary["drivers"][run_id]["aggregate"]
    return {"iteration": iteration, "run": run_id, "beta": beta, "distance_m": d["driving_distance_m"],
            "collisions": d["collisions"], "collisions_per_100m": d["collisions_per_100m_ci"],
            "interventions_per_100m": d["interventions_per_100m_ci"], "collision_free_share": d["collision_free_share_ci"],
            "report": summary.get("report")}


def _attach_expert(path: Path, ex: dict[str, Any], report: str | None) -> None:
    """Give an iteration's closed-loop figures the expert's from iteration 0 (same suite, same
    episodes, deterministic), and say on which figures the run differs from it."""
    from server.closedloop.intervals import differ
    from server.closedloop.metrics import CI_KEYS

    cl = json.loads(path.read_text())
    cl["expert"] = ex
    cl["expert_report"] = report
    cl["differ_from_expert"] = {k: differ(cl["aggregate"][k], ex[k]) for k in CI_KEYS}
    path.write_text(json.dumps(cl, indent=1, default=lambda _: None))


def _check_expert_labels(lib: Any, sessions: list[str], run_id: str) -> None:
    """Refuse, before any roll-out, a start whose own sessions cannot be relabelled by the expert."""
    from server.datasets.build import BuildError, expert_labels

    for sid in sessions:
        try:
            expert_labels(sid, lib.index(lib.session(sid)))
        except BuildError as exc:
            raise ValueError(f"run {run_id} was trained on a session DAgger cannot aggregate: {exc}") from None


def _base_sessions(run_dir: Path) -> list[str]:
    """The sessions of the starting run's dataset (none for a run without one)."""
    cfg_file = run_dir / "config.json"
    ds = json.loads(cfg_file.read_text()).get("dataset") if cfg_file.exists() else ""
    card = Path(ds) / "card.json" if ds else None
    if card is None or not card.exists():
        return []
    return [s["id"] for s in json.loads(card.read_text()).get("sessions", [])]


def run_dagger(cfg: DaggerConfig, data_dir: str | Path, progress: Progress | None = None,
               should_stop: Callable[[], bool] | None = None) -> dict[str, Any]:
    """Run the chain; return the final ``dagger.json`` content (see the module docstring)."""
    from server.catalog import Catalog
    from server.catalog import runs as R
    from server.closedloop.curve import write_curve_report
    from server.closedloop.pool import EpisodeTask, run_tasks
    from server.closedloop.runner import run_closed_loop
    from server.curate.library import Library
    from server.datasets.build import BuildConfig, build_dataset
    from server.learn import service
    from server.learn.config import TrainConfig
    from server.learn.evaluate import best_checkpoint
    from server.learn.model_export import export_run
    from server.learn.train import train
    from server.settings import DataDir

    paths = DataDir(Path(data_dir)).ensure()
    catalog = Catalog(paths.catalog)
    emit = progress or (lambda ev: None)
    stop = should_stop or (lambda: False)
    start_dir = service.run_dir(paths, cfg.from_run)
    if not (start_dir / "config.json").exists():
        raise FileNotFoundError(f"no run {cfg.from_run!r} in {paths.runs}")
    parent_cfg = TrainConfig.from_dict(json.loads((start_dir / "config.json").read_text()))
    if not (start_dir / "export").is_dir():
        emit({"type": "phase", "phase": "export", "iteration": 0, "run": cfg.from_run})
        export_run(start_dir)
    suite = get_suite(cfg.suite)
    worlds = list(cfg.worlds) or suite.worlds
    cfg.dagger_id = cfg.dagger_id or new_dagger_id()
    out = paths.root / "dagger" / cfg.dagger_id
    out.mkdir(parents=True, exist_ok=True)
    state: dict[str, Any] = {"id": cfg.dagger_id, "config": asdict(cfg), "suite": suite.to_dict(),
                             "beta_schedule": f"beta_i = {cfg.beta0:g} x {cfg.decay:g}^(i-1), drawn per 1 s segment",
                             "base_sessions": _base_sessions(start_dir), "iterations": [], "expert": None,
                             "expert_aggregate": None, "pending": None, "status": "running"}
    _check_expert_labels(Library(paths, catalog), state["base_sessions"], cfg.from_run)
    if (out / "dagger.json").exists():  # resume the chain (a requeued job, or `steerlab dagger --resume`)
        old = json.loads((out / "dagger.json").read_text())
        if old.get("config", {}).get("from_run") != cfg.from_run:
            raise ValueError(f"DAgger {cfg.dagger_id} started from {old.get('config', {}).get('from_run')!r}, not {cfg.from_run!r}")
        state.update({k: old[k] for k in ("iterations", "expert", "expert_aggregate", "pending", "base_sessions") if k in old})
        state["status"] = "running"

    def save() -> None:
        (out / "dagger.json").write_text(json.dumps(state, indent=1, default=lambda _: None))
        for it in state["iterations"]:
            (paths.runs / it["run"] / "dagger.json").write_text(json.dumps(
                {"id": state["id"], "suite": state["suite"], "expert": state["expert"],
                 "curve": [p["point"] for p in state["iterations"]], "report": str(out / "report.html")},
                indent=1, default=lambda _: None))
        write_curve_report(state, out / "report.html")

    tags = {"dagger": cfg.dagger_id}
    total = cfg.iterations + 1
    emit({"type": "start", "dagger": cfg.dagger_id, "iterations": cfg.iterations, "total": total, "suite": suite.tag,
          "resumed_at": len(state["iterations"])})
    if not state["iterations"]:
        emit({"type": "phase", "phase": "suite", "iteration": 0, "run": cfg.from_run, "done": 0, "total": total})
        s0 = run_closed_loop([cfg.from_run], data_dir=paths.root, suite=suite, workers=cfg.workers, out=out / "suite-0", backend=cfg.backend,
                             tags={**tags, "iteration": 0}, record=cfg.record_suites)
        ex = s0["drivers"]["expert"]["aggregate"]
        state["expert_aggregate"] = ex
        state["expert_report"] = s0.get("report")
        state["expert"] = {"collisions_per_100m": ex["collisions_per_100m_ci"], "interventions_per_100m": ex["interventions_per_100m_ci"],
                           "collision_free_share": ex["collision_free_share_ci"], "distance_m": ex["driving_distance_m"]}
        state["iterations"].append({"iteration": 0, "run": cfg.from_run, "sessions": [], "dataset": None, "beta": None,
                                    "point": _curve_point(0, cfg.from_run, s0, None)})
        save()
    current = state["iterations"][-1]["run"]
    rollout_sessions = [sid for it in state["iterations"] for sid in it.get("sessions") or []]
    for i in range(len(state["iterations"]), cfg.iterations + 1):
        if stop():
            state["status"] = "stopped"
            break
        beta = cfg.beta(i)
        cur_dir = service.run_dir(paths, current)
        pending: dict[str, Any] = state["pending"] if (state["pending"] or {}).get("iteration") == i else {"iteration": i}
        state["pending"] = pending
        if "sessions" not in pending:  # 1-2. roll out and record
            emit({"type": "phase", "phase": "rollout", "iteration": i, "beta": beta, "done": i, "total": total})
            tasks = [EpisodeTask(driver=current, preset=w, seed=seed, seconds=cfg.seconds, episode=k,
                                 export=str(cur_dir / "export"), rate_hz=suite.rate_hz, delay_ticks=suite.delay_ticks,
                                 takeover_s=suite.takeover_s, noise=suite.noise, beta=beta, mix_seed=seed, backend=cfg.backend,
                                 expert_view=cfg.expert_view, data_dir=str(paths.root),
                                 metadata={**tags, "iteration": i, "beta": beta, "from_run": current, "driver": current,
                                           "purpose": "dagger roll-out", "expert_view": cfg.expert_view})
                     for k, (w, seed) in enumerate(cfg.rollout_pairs(i, worlds))]
            pending["sessions"] = [e.session_id for e in run_tasks(tasks, cfg.workers) if e.session_id]
            save()
        new_sessions = pending["sessions"]
        sessions = list(dict.fromkeys(state["base_sessions"] + rollout_sessions + new_sessions))
        if "dataset" not in pending:  # 3. aggregate
            if cfg.prune_datasets:
                _prune_previous(paths, catalog, state, out, emit)
                save()
            emit({"type": "phase", "phase": "dataset", "iteration": i, "sessions": len(new_sessions), "done": i, "total": total})
            ds = build_dataset(Library(paths, catalog), BuildConfig(
                sessions=sessions, name=f"{cfg.dagger_id} iteration {i}", label="expert", modes=ROLLOUT_MODES, seed=cfg.seed,
                latency_shift_ms=0.0, max_rate_hz=cfg.dataset_rate_hz))
            pending["dataset"] = ds.id
            save()
        run_id = f"{cfg.dagger_id}-it{i}"
        new_dir = service.run_dir(paths, run_id)
        lineage = {"dagger": cfg.dagger_id, "iteration": i, "parent_run": current, "beta": beta, "dataset": pending["dataset"],
                   "sessions": new_sessions, "aggregated_sessions": sessions}
        emit({"type": "phase", "phase": "train", "iteration": i, "run": run_id, "dataset": pending["dataset"], "done": i,
              "total": total})
        if not (new_dir / "config.json").exists():  # 4. retrain, warm-started (a resumed chain continues its last.pt)
            service.create_run(catalog, paths, pending["dataset"], run_id, model=parent_cfg.model, preset=parent_cfg.preset,
                               model_overrides=parent_cfg.model_overrides, epochs=cfg.epochs,
                               lr=parent_cfg.lr if cfg.lr is None else cfg.lr, seed=cfg.seed, device=cfg.device,
                               amp=cfg.amp or parent_cfg.amp, augment=parent_cfg.augment,
                               init_from=str(best_checkpoint(cur_dir)))
            (new_dir / "lineage.json").write_text(json.dumps(lineage, indent=1))
        R.update_run(catalog, run_id, status="training", note=f"DAgger {cfg.dagger_id} iteration {i} from {current}")
        tcfg = TrainConfig.from_dict(json.loads((new_dir / "config.json").read_text()))
        summary = train(tcfg, new_dir, resume=True, should_stop=stop)
        R.update_run(catalog, run_id, status="trained" if summary["status"] != "cancelled" else "cancelled",
                     epochs_done=summary["epochs_done"], best_val_loss=summary["best_val_loss"], best_epoch=summary["best_epoch"])
        if summary["status"] == "cancelled":
            state["status"] = "stopped"
            break
        export_run(new_dir)
        emit({"type": "phase", "phase": "suite", "iteration": i, "run": run_id, "done": i, "total": total})
        si = run_closed_loop([run_id], data_dir=paths.root, suite=suite, expert=False, workers=cfg.workers, backend=cfg.backend,  # 5. measure
                             out=out / f"suite-{i}", tags={**tags, "iteration": i}, record=cfg.record_suites)
        _attach_expert(new_dir / "closedloop.json", state["expert_aggregate"], state.get("expert_report"))
        state["iterations"].append({**lineage, "run": run_id, "point": _curve_point(i, run_id, si, beta)})
        state["pending"] = None
        rollout_sessions += new_sessions
        save()
        current = run_id
        emit({"type": "iteration", "iteration": i, "run": run_id, "done": i + 1, "total": total,
              "collisions_per_100m": state["iterations"][-1]["point"]["collisions_per_100m"]["value"]})
    if state["status"] == "running":
        state["status"] = "done"
    save()
    catalog.close()
    emit({"type": "end", "dagger": cfg.dagger_id, "status": state["status"], "report": str(out / "report.html")})
    return state
