"""``run_closed_loop``: N seeded episodes per model in held-out sim worlds, the expert as reference.

Called by ``steerlab closedloop`` and ``steerlab eval RUN... --closed-loop``
(:mod:`server.cli.closedloop`), by the deploy page (a job of the server's queue,
:mod:`server.closedloop.worker`), or directly. Writes ``<out>/summary.json``,
``<out>/report.html`` and ``<out>/progress.jsonl``; default ``<out>`` is
``<data>/closedloop/<timestamp>/``. Each run also gets ``runs/<id>/closedloop.json``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

from server.closedloop.episodes import RATE_HZ, TAKEOVER_S, EpisodeResult, run_episode
from server.closedloop.metrics import aggregate, episode_metrics
from server.closedloop.report import render_report
from server.settings import default_data_dir

HELD_OUT_SEED0 = 1000
"""Evaluation seeds start here; recording seeds (the sim's default 0 and small numbers) stay below."""


def training_worlds(run_dir: Path) -> list[str]:
    """The sim presets the run's dataset was recorded in (from the dataset card's sessions)."""
    card_file = run_dir / "export" / "model_card.json"
    path = None
    if card_file.exists():
        path = json.loads(card_file.read_text()).get("dataset", {}).get("path")
    if not path and (run_dir / "config.json").exists():
        path = json.loads((run_dir / "config.json").read_text()).get("dataset")
    if not path or not (Path(path) / "card.json").exists():
        return []
    card = json.loads((Path(path) / "card.json").read_text())
    worlds = [s.get("world") for s in card.get("sessions", [])]
    from robot_agent.sim import WORLD_PRESETS

    return sorted({w for w in worlds if w in WORLD_PRESETS})


def training_pairs(run_dir: Path) -> set[tuple[str, int]]:
    """(world, seed) pairs of the training sessions, where the dataset card records seeds."""
    try:
        card_path = Path(json.loads((run_dir / "export" / "model_card.json").read_text())["dataset"]["path"]) / "card.json"
        card = json.loads(card_path.read_text())
    except (OSError, KeyError, ValueError, TypeError):
        return set()
    return {(s["world"], int(s["seed"])) for s in card.get("sessions", []) if s.get("world") and s.get("seed") is not None}


def episode_plan(worlds: list[str], episodes: int, seed0: int, exclude: set[tuple[str, int]]) -> list[tuple[str, int]]:
    """``episodes`` (world, seed) pairs: worlds in turn, seeds counting up from ``seed0``, skipping training pairs."""
    plan, seed = [], seed0
    while len(plan) < episodes:
        world = worlds[len(plan) % len(worlds)]
        if (world, seed) not in exclude:
            plan.append((world, seed))
        seed += 1
    return plan


def run_closed_loop(run_ids: list[str], episodes: int = 5, seconds: float = 60.0, *, data_dir: str | Path | None = None,
                    worlds: list[str] | None = None, seed0: int = HELD_OUT_SEED0, backend: str = "onnx",
                    threads: int | None = None, expert: bool = True, delay_ticks: int = 1, takeover_s: float = TAKEOVER_S,
                    out: str | Path | None = None, noise: bool = True, rate_hz: float = RATE_HZ,
                    progress: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Evaluate each run's exported model closed-loop; return the summary (also written to ``out``).

    Every model (and the expert) drives the same ``episodes`` (world, seed) pairs. ``worlds``
    defaults to the presets of the first run's training sessions (unseen seeds of seen worlds),
    or ``["office"]`` when the dataset card does not say.
    """
    from robot_agent.autopilot import describe, load_model

    data = Path(data_dir) if data_dir is not None else default_data_dir()
    run_dirs = {r: data / "runs" / r for r in run_ids}
    for r, d in run_dirs.items():
        if not (d / "export").is_dir():
            raise FileNotFoundError(f"run {r!r} has no export/ (export the model first)")
    first = next(iter(run_dirs.values()), None)
    worlds = list(worlds or (training_worlds(first) if first else []) or ["office"])
    exclude = set().union(*(training_pairs(d) for d in run_dirs.values())) if run_dirs else set()
    plan = episode_plan(worlds, episodes, seed0, exclude)
    out_dir = Path(out) if out else data / "closedloop" / time.strftime("%Y%m%d-%H%M%S")
    out_dir.mkdir(parents=True, exist_ok=True)
    log = open(out_dir / "progress.jsonl", "a", encoding="utf-8")

    def emit(ev: dict[str, Any]) -> None:
        log.write(json.dumps({"t": round(time.time(), 3), **ev}) + "\n")
        log.flush()
        if progress is not None:
            progress(ev)

    drivers: list[tuple[str, Any, Any]] = []
    for r, d in run_dirs.items():
        predictor = load_model(d / "export", backend, threads)
        drivers.append((r, predictor, describe(predictor, r)))
    if expert:
        drivers.append(("expert", None, None))
    total = len(plan) * len(drivers)
    emit({"type": "start", "drivers": [n for n, _, _ in drivers], "plan": plan, "seconds": seconds, "total": total})
    results: dict[str, list[EpisodeResult]] = {}
    summary: dict[str, Any] = {
        "settings": {"episodes": episodes, "seconds": seconds, "worlds": worlds, "seed0": seed0, "plan": plan,
                     "rate_hz": rate_hz, "delay_ticks": delay_ticks, "takeover_s": takeover_s, "backend": backend,
                     "noise": noise},
        "drivers": {},
    }
    done = 0
    try:
        for name, predictor, info in drivers:
            results[name] = []
            for preset, seed in plan:
                ep = run_episode(preset, seed, seconds, predictor=predictor, info=info, delay_ticks=delay_ticks,
                                 takeover_s=takeover_s, noise=noise, rate_hz=rate_hz)
                results[name].append(ep)
                done += 1
                m = episode_metrics(ep)
                emit({"type": "episode", "driver": name, "done": done, "total": total, **{k: m[k] for k in (
                    "preset", "seed", "driving_distance_m", "driving_collisions", "interventions", "wall_s")}})
            per = [episode_metrics(e) for e in results[name]]
            summary["drivers"][name] = {"model": None if info is None else info.summary(), "aggregate": aggregate(per),
                                        "episodes": per}
    finally:
        emit({"type": "end", "done": done, "total": total})
        log.close()
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=_nan_safe))
    (out_dir / "report.html").write_text(render_report(summary, results), encoding="utf-8")
    for r, d in run_dirs.items():
        (d / "closedloop.json").write_text(json.dumps({"report": str(out_dir / "report.html"), **summary["drivers"][r],
                                                       "settings": summary["settings"]}, indent=1, default=_nan_safe))
    summary["report"] = str(out_dir / "report.html")
    return summary


def _nan_safe(v: Any) -> Any:
    return None
