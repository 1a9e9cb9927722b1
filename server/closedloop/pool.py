"""Run closed-loop episodes, in parallel processes where that helps.

An :class:`EpisodeTask` is everything one episode needs, picklable, so that a pool of
``spawn``-ed processes (fresh interpreters: MuJoCo's GL contexts and ONNX Runtime do not
survive ``fork``) can drive episodes side by side. Each process loads a model once and keeps
one :class:`RecordingManager` on the shared catalog (SQLite in WAL mode, safe across
processes). On the 2-core VM two processes nearly halve a suite's wall time (see
docs/deploy.md); ``workers=1`` runs inline, in this process.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from server.closedloop.episodes import EpisodeResult, Mixing, run_episode

RECORDER_QUEUE = 4096
"""Faster than real time the writer must absorb bursts: a deeper queue than the server's."""


@dataclass
class EpisodeTask:
    """One episode of one driver: world, seed, settings, and where to record it."""

    driver: str  # a run id, or "expert"
    preset: str
    seed: int
    seconds: float
    episode: int = 0
    export: str | None = None  # the run's export folder; None drives the expert
    backend: str = "onnx"
    threads: int | None = 1
    rate_hz: float = 30.0
    delay_ticks: int = 1
    takeover_s: float = 3.0
    noise: bool = True
    beta: float | None = None  # DAgger: expert share by β-mixing (None: no mixing)
    mix_seed: int = 0
    expert_view: str = "full"  # what the episode's expert perceives (robot_agent.sim.expert): it labels and mixes
    data_dir: str | None = None  # record into this data dir's catalog; None: no recording
    metadata: dict[str, Any] = field(default_factory=dict)


_predictors: dict[tuple[str, str], tuple[Any, Any]] = {}
_recorders: dict[str, Any] = {}


def _predictor(task: EpisodeTask) -> tuple[Any, Any]:
    key = (str(task.export), task.backend)
    if key not in _predictors:
        from robot_agent.autopilot import describe, load_model

        p = load_model(Path(str(task.export)), task.backend, task.threads)
        _predictors[key] = (p, describe(p, task.driver))
    return _predictors[key]


def _recorder(data_dir: str) -> Any:
    if data_dir not in _recorders:
        from server.catalog import Catalog
        from server.recording.manager import RecordingManager
        from server.settings import DataDir

        paths = DataDir(Path(data_dir)).ensure()
        _recorders[data_dir] = RecordingManager(paths, Catalog(paths.catalog), queue_size=RECORDER_QUEUE)
    return _recorders[data_dir]


def robot_id_for(task: EpisodeTask) -> str:
    """A valid robot id naming the driver and the episode (the recorder keys sessions by it)."""
    slug = re.sub(r"[^A-Za-z0-9_-]", "-", task.driver)
    if len(slug) > 28:  # keep the tail (a DAgger run's iteration), from a word boundary
        tail = slug[-28:]
        slug = tail[tail.index("-") + 1:] if "-" in tail[:-1] else tail
    return f"cl-{slug}-{task.preset}-{task.seed}"[:64]


def run_task(task: EpisodeTask) -> EpisodeResult:
    """Drive (and record) one episode; in a pool process or inline."""
    predictor = info = None
    if task.export is not None:
        predictor, info = _predictor(task)
    recording = None
    rid = robot_id_for(task)
    if task.data_dir is not None:
        from server.closedloop.record import EpisodeRecording

        meta = {"operator": task.driver, "world": task.preset, "seed": task.seed, "rate_hz": task.rate_hz,
                "collector": "steerlab closed loop", "episode": task.episode, **task.metadata}
        recording = EpisodeRecording(_recorder(task.data_dir), rid, meta)
    mixing = Mixing(task.beta, task.mix_seed) if task.beta is not None else None
    return run_episode(task.preset, task.seed, task.seconds, predictor=predictor, info=info, delay_ticks=task.delay_ticks,
                       takeover_s=task.takeover_s, noise=task.noise, rate_hz=task.rate_hz, mixing=mixing,
                       recording=recording, robot_id=rid, expert_view=task.expert_view)


def run_tasks(tasks: list[EpisodeTask], workers: int = 1,
              on_done: Callable[[int, EpisodeTask, EpisodeResult], None] | None = None) -> list[EpisodeResult]:
    """Every task's result, in the order of ``tasks``; ``on_done(i, task, result)`` as each ends."""
    results: list[EpisodeResult | None] = [None] * len(tasks)
    if workers <= 1 or len(tasks) <= 1:
        for i, t in enumerate(tasks):
            results[i] = run_task(t)
            if on_done:
                on_done(i, t, results[i])  # type: ignore[arg-type]
        return results  # type: ignore[return-value]
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        futures = {pool.submit(run_task, t): i for i, t in enumerate(tasks)}
        for fut in as_completed(futures):
            i = futures[fut]
            results[i] = fut.result()
            if on_done:
                on_done(i, tasks[i], results[i])  # type: ignore[arg-type]
    return results  # type: ignore[return-value]
