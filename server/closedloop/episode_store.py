"""Finished closed-loop episodes kept on disk, so that a cut-off evaluation resumes episode by episode.

A standard suite is 32 episodes per driver; at about 100 s of wall time each on two cores, an
evaluation cut off by a restart (a server stopped, a session ended) would otherwise start over
and lose up to an hour. :func:`save` writes each episode's result to ``<out>/episodes/`` as it
ends (atomically: a temporary file renamed); :func:`load` gives it back when the same
evaluation is run again into the same folder, but only if everything that decides the episode
(driver, model export and the weights its card names, runtime, world, seed, seconds, rate,
latency, take-over rule, noise, β-mixing) is the same as recorded, so a changed setting is always driven anew.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import asdict
from pathlib import Path
from typing import Any

from server.closedloop.episodes import EpisodeResult, Tick

EPISODES_DIR = "episodes"
FORMAT = 2


def model_identity(export: str | None) -> dict[str, Any] | None:
    """Which trained weights an export holds, from its model card (run, checkpoint epoch, best
    validation loss, parameters): the same after a re-export of the same checkpoint, different
    after retraining. None for the expert; ``{"card": None}`` when the card is unreadable."""
    if export is None:
        return None
    try:
        card = json.loads((Path(export) / "model_card.json").read_text())
    except (OSError, ValueError):
        return {"card": None}
    return {k: card.get(k) for k in ("run", "arch", "params", "checkpoint_epoch", "best_val_loss")}


def identity(task: Any) -> dict[str, Any]:
    """What decides an :class:`~server.closedloop.pool.EpisodeTask`'s outcome (not where it is recorded)."""
    return {"format": FORMAT, "driver": task.driver, "export": task.export, "model": model_identity(task.export),
            "backend": task.backend if task.export else None,
            "preset": task.preset, "seed": int(task.seed), "seconds": float(task.seconds), "rate_hz": float(task.rate_hz),
            "delay_ticks": int(task.delay_ticks), "takeover_s": float(task.takeover_s), "noise": bool(task.noise),
            "beta": task.beta, "mix_seed": int(task.mix_seed) if task.beta is not None else None,
            # the expert's view decides take-overs and mixing; named only when not the default,
            # so episodes kept before it existed (all full view) are still recognised
            **({"expert_view": task.expert_view} if getattr(task, "expert_view", "full") != "full" else {})}


def path_for(out_dir: Path, index: int, task: Any) -> Path:
    """``<out>/episodes/<index>-<driver>-<world>-<seed>.json`` (the driver slugged to a file name)."""
    slug = re.sub(r"[^A-Za-z0-9_-]", "-", str(task.driver))[-60:]
    return Path(out_dir) / EPISODES_DIR / f"{index:04d}-{slug}-{task.preset}-{int(task.seed)}.json"


def save(out_dir: Path, index: int, task: Any, result: EpisodeResult) -> Path:
    """Keep one finished episode (its identity and result) for a later resume."""
    path = path_for(out_dir, index, task)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"identity": identity(task), "result": asdict(result)}
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, separators=(",", ":")))
    os.replace(tmp, path)
    return path


def load(out_dir: Path, index: int, task: Any) -> EpisodeResult | None:
    """The episode kept for this task, or None when there is none, it is unreadable, or it was
    driven with other settings."""
    path = path_for(out_dir, index, task)
    try:
        data = json.loads(path.read_text())
        if data.get("identity") != identity(task):
            return None
        r = dict(data["result"])
        r["ticks"] = [Tick(**t) for t in r.get("ticks", [])]
        return EpisodeResult(**r)
    except (OSError, ValueError, TypeError, KeyError):
        return None
