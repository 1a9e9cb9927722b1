"""``run_closed_loop``: N seeded episodes per model in held-out sim worlds, the expert as reference.

Called by ``steerlab closedloop`` and ``steerlab eval RUN... --closed-loop``
(:mod:`server.cli.closedloop`), by the deploy page (a job of the server's queue,
:mod:`server.closedloop.worker`), or directly. Writes ``<out>/summary.json``,
``<out>/report.html`` and ``<out>/progress.jsonl``; default ``<out>`` is
``<data>/closedloop/<timestamp>/``, with the report's figures in ``figures/`` and ``figures.zip``.
Each run also gets ``runs/<id>/closedloop.json``. Every finished episode is kept in
``<out>/episodes/`` (:mod:`server.closedloop.episode_store`): run again into the same ``out``,
an evaluation that was cut off drives only the episodes it had not finished.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from robot_agent.sim.robot import CAMERA_FOV_DEG
from robot_agent.sim.views import VIEWS as EXPERT_VIEWS
from server.closedloop import contacts, episode_store
from server.closedloop.episodes import RATE_HZ, TAKEOVER_S, EpisodeResult
from server.closedloop.metrics import (
    INTERVAL_METHODS,
    aggregate,
    by_world,
    comparisons,
    episode_metrics,
)
from server.closedloop.pool import EpisodeTask, run_tasks
from server.closedloop.report import write_report
from server.closedloop.suite import HELD_OUT_SEED0, Suite, check_held_out, get_suite
from server.settings import default_data_dir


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
    plan: list[tuple[str, int]] = []
    seed = seed0
    while len(plan) < episodes:
        world = worlds[len(plan) % len(worlds)]
        if (world, seed) not in exclude:
            plan.append((world, seed))
        seed += 1
    return plan


def custom_suite(worlds: list[str], episodes: int, seconds: float, seed0: int, exclude: set[tuple[str, int]], *,
                 rate_hz: float = RATE_HZ, delay_ticks: int = 1, takeover_s: float = TAKEOVER_S, noise: bool = True) -> Suite:
    """An ad-hoc suite (``--episodes/--seconds/--worlds``): not versioned, named ``custom``."""
    plan = episode_plan(worlds, episodes, seed0, exclude)
    return Suite("custom", 0, tuple(plan), seconds, rate_hz=rate_hz, delay_ticks=delay_ticks, takeover_s=takeover_s,
                 noise=noise, description=f"{episodes} episodes in {', '.join(worlds)} from seed {seed0}")


def run_closed_loop(run_ids: list[str], episodes: int = 5, seconds: float = 60.0, *, data_dir: str | Path | None = None,
                    worlds: list[str] | None = None, seed0: int = HELD_OUT_SEED0, backend: str = "onnx",
                    threads: int | None = 1, expert: bool = True, delay_ticks: int = 1, takeover_s: float = TAKEOVER_S,
                    out: str | Path | None = None, noise: bool = True, rate_hz: float = RATE_HZ,
                    progress: Callable[[dict[str, Any]], None] | None = None, suite: str | Suite | None = None,
                    record: bool = True, workers: int = 1, tags: dict[str, Any] | None = None,
                    expert_views: Sequence[str] = ()) -> dict[str, Any]:
    """Evaluate each run's exported model closed-loop; return the summary (also written to ``out``).

    With ``suite`` (a name from :data:`server.closedloop.suite.SUITES`, or a :class:`Suite`) the
    suite's fixed episodes and settings are driven and the other episode arguments are ignored;
    without, an ad-hoc plan of ``episodes`` (world, seed) pairs is made from ``worlds`` (default:
    the presets of the first run's training sessions, or ``["office"]``). Every model and the
    expert drive the same episodes. ``record`` writes each episode as a session (tagged with
    the suite, driver and episode, plus ``tags``); ``workers`` > 1 drives episodes in that many
    processes. ``expert_views`` adds a reference expert per view named (``camera``,
    ``camera-memory``: :mod:`robot_agent.sim.expert`), as drivers ``expert-<view>`` on the same
    episodes; each such episode's expert sees only that view, take-overs included.
    """
    unknown = [v for v in expert_views if v not in EXPERT_VIEWS or v == "full"]
    if unknown:
        raise ValueError(f"unknown expert view(s) {', '.join(map(repr, unknown))}; extra reference experts are "
                         f"{', '.join(v for v in EXPERT_VIEWS if v != 'full')} (the full-view expert is `expert`)")
    data = Path(data_dir) if data_dir is not None else default_data_dir()
    run_dirs = {r: data / "runs" / r for r in run_ids}
    for r, d in run_dirs.items():
        if not d.is_dir():
            raise FileNotFoundError(f"no run {r!r} in {data / 'runs'}; name a trained, exported run (the Runs page lists them)")
        if not (d / "export").is_dir():
            raise FileNotFoundError(f"run {r!r} has no export/; export the model first: steerlab export {r}")
    exclude = set().union(*(training_pairs(d) for d in run_dirs.values())) if run_dirs else set()
    if suite is not None:
        sv = get_suite(suite) if isinstance(suite, str) else suite
        check_held_out(sv, exclude)
    else:
        first = next(iter(run_dirs.values()), None)
        worlds = list(worlds or (training_worlds(first) if first else []) or ["office"])
        sv = custom_suite(worlds, episodes, seconds, seed0, exclude, rate_hz=rate_hz, delay_ticks=delay_ticks,
                          takeover_s=takeover_s, noise=noise)
    out_dir = Path(out) if out else data / "closedloop" / time.strftime("%Y%m%d-%H%M%S")
    out_dir.mkdir(parents=True, exist_ok=True)
    log = open(out_dir / "progress.jsonl", "a", encoding="utf-8")

    def emit(ev: dict[str, Any]) -> None:
        log.write(json.dumps({"t": round(time.time(), 3), **ev}) + "\n")
        log.flush()
        if progress is not None:
            progress(ev)

    if record:  # migrate the catalog here, once, before episode processes open it side by side
        from server.catalog import Catalog
        from server.settings import DataDir

        Catalog(DataDir(data).ensure().catalog).close()
    views = {f"expert-{v}": v for v in dict.fromkeys(expert_views)}
    names = list(run_dirs) + (["expert"] if expert else []) + list(views)
    tasks = [EpisodeTask(driver=name, preset=w, seed=seed, seconds=sv.seconds, episode=i, expert_view=views.get(name, "full"),
                         export=str(run_dirs[name] / "export") if name in run_dirs else None, backend=backend, threads=threads,
                         rate_hz=sv.rate_hz, delay_ticks=sv.delay_ticks, takeover_s=sv.takeover_s, noise=sv.noise,
                         data_dir=str(data) if record else None,
                         metadata={"suite": sv.tag, "driver": name, "closedloop": out_dir.name, **(tags or {})})
             for name in names for i, (w, seed) in enumerate(sv.pairs)]
    plan = [tuple(p) for p in sv.pairs]
    kept = {i: ep for i, t in enumerate(tasks) if (ep := episode_store.load(out_dir, i, t)) is not None}
    todo = [i for i in range(len(tasks)) if i not in kept]
    emit({"type": "start", "drivers": names, "plan": plan, "seconds": sv.seconds, "total": len(tasks), "suite": sv.tag,
          "workers": workers, "resumed": len(kept)})
    done = [len(kept)]
    t_start = time.perf_counter()

    def on_done(j: int, task: EpisodeTask, ep: EpisodeResult) -> None:
        episode_store.save(out_dir, todo[j], task, ep)
        done[0] += 1
        m = episode_metrics(ep)
        emit({"type": "episode", "driver": task.driver, "done": done[0], "total": len(tasks), "session_id": ep.session_id,
              **{k: m[k] for k in ("preset", "seed", "driving_distance_m", "driving_collisions", "interventions", "wall_s")}})

    try:
        driven = run_tasks([tasks[i] for i in todo], workers, on_done)
    finally:
        emit({"type": "end", "done": done[0], "total": len(tasks)})
        log.close()
    wall = time.perf_counter() - t_start
    by_index = {**kept, **dict(zip(todo, driven))}
    eps = [by_index[i] for i in range(len(tasks))]
    results: dict[str, list[EpisodeResult]] = {n: [] for n in names}
    for task, ep in zip(tasks, eps):
        results[task.driver].append(ep)
    summary: dict[str, Any] = {
        "suite": sv.to_dict(),
        "settings": {"episodes": len(sv.pairs), "seconds": sv.seconds, "worlds": sv.worlds, "seed0": min(s for _, s in sv.pairs),
                     "plan": plan, "rate_hz": sv.rate_hz, "delay_ticks": sv.delay_ticks, "takeover_s": sv.takeover_s,
                     "backend": backend, "noise": sv.noise, "workers": workers, "recorded": record,
                     "camera_fov_deg": CAMERA_FOV_DEG},
        "intervals": dict(INTERVAL_METHODS),
        "wall_s": round(wall, 1),
        "resumed_episodes": len(kept),
        "drivers": {},
    }
    for name in names:
        per = [{**episode_metrics(e), "session_id": e.session_id} for e in results[name]]
        info = None
        if name in run_dirs:
            card = run_dirs[name] / "export" / "model_card.json"
            info = json.loads(card.read_text()).get("model") if card.exists() else None
        summary["drivers"][name] = {"model": info, "aggregate": aggregate(per), "by_world": by_world(per),
                                    "contacts": contacts.summarize([c for e in results[name] for c in e.contacts]),
                                    "episodes": per}
    summary["differ_from_expert"] = comparisons(summary["drivers"])
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=_nan_safe))
    write_report(out_dir, summary, results)
    for r, d in run_dirs.items():
        (d / "closedloop.json").write_text(json.dumps({"report": str(out_dir / "report.html"), **summary["drivers"][r],
                                                       "settings": summary["settings"], "suite": summary["suite"],
                                                       "expert": summary["drivers"].get("expert", {}).get("aggregate"),
                                                       "differ_from_expert": summary["differ_from_expert"].get(r)},
                                                      indent=1, default=_nan_safe))
    summary["report"] = str(out_dir / "report.html")
    return summary


def default_workers() -> int:
    """One episode process per core, at most 2 (the VM has 2; more only add contention)."""
    import os

    return max(1, min(2, os.cpu_count() or 1))


def _nan_safe(v: Any) -> Any:
    return None
