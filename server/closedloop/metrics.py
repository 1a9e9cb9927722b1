"""Closed-loop metrics from episode traces (definitions in docs/deploy.md).

Distances are path lengths of the chassis in the sim. "Driving" means ticks where the driver
under test (the model, or the expert in reference runs) is in control; the safety operator's
take-overs are counted apart, so a model is not credited with the distance the operator drove.
"""

from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np

from robot_agent.safety import STEERING_LEVELS, level_of
from server.closedloop.episodes import EpisodeResult
from server.closedloop.intervals import METHODS, differ, rate_per_100m, wilson_interval

LEVEL_KEYS = [f"{w:+.1f}" for w in STEERING_LEVELS]


def episode_metrics(ep: EpisodeResult) -> dict[str, Any]:
    """Per-episode figures: distance, collisions, interventions, time stuck, steering shares."""
    ticks = ep.ticks
    if len(ticks) < 2:
        return {"preset": ep.preset, "seed": ep.seed, "ticks": len(ticks), "distance_m": 0.0, "driving_distance_m": 0.0,
                "collisions": 0, "driving_collisions": 0, "interventions": 0, "time_stuck_s": 0.0, "driving_s": 0.0,
                "level_share": {k: 0.0 for k in LEVEL_KEYS}, "wall_s": ep.wall_s}
    xy = np.array([(t.x, t.y) for t in ticks])
    step = np.r_[0.0, np.hypot(*np.diff(xy, axis=0).T)]
    dt = np.r_[np.diff([t.t for t in ticks]), 0.0]
    driving = np.array([t.driver != "safety" for t in ticks])
    coll = np.array([t.collisions for t in ticks])
    onset = np.r_[False, np.diff(coll) > 0]
    # A collision seen at tick i happened while tick i-1's driver drove (it may trigger a take-over at i).
    drove_into = np.r_[True, driving[:-1]]
    levels = np.array([level_of(t.angular) for t in ticks[:]])
    share = {k: float(dt[driving & (levels == i - 3)].sum() / max(dt[driving].sum(), 1e-9)) for i, k in enumerate(LEVEL_KEYS)}
    return {
        "preset": ep.preset,
        "seed": ep.seed,
        "ticks": len(ticks),
        "sim_s": round(ticks[-1].t, 3),
        "distance_m": float(step.sum()),
        "driving_distance_m": float(step[driving].sum()),
        "driving_s": float(dt[driving].sum()),
        "collisions": int(onset.sum()),
        "driving_collisions": int((onset & drove_into).sum()),
        "interventions": len(ep.interventions),
        "intervention_causes": {c: sum(1 for i in ep.interventions if i["cause"] == c) for c in ("collision", "stuck")},
        "time_stuck_s": float(dt[np.array([t.stuck for t in ticks])].sum()),
        "time_in_collision_s": float(dt[np.array([t.in_collision for t in ticks])].sum()),
        "takeover_s": float(dt[~driving].sum()),
        "level_share": share,
        "mean_abs_angular": float(np.mean([abs(t.angular) for t, d in zip(ticks, driving) if d] or [0.0])),
        "wall_s": round(ep.wall_s, 2),
        "speedup": round(ticks[-1].t / ep.wall_s, 2) if ep.wall_s > 0 else None,
        "model_ms": ep.model_ms,
    }


def _between(distance: float, events: int) -> dict[str, Any]:
    """Mean distance between events; with none, the distance driven is a lower bound."""
    if events == 0:
        return {"value": distance, "lower_bound": True}
    return {"value": distance / events, "lower_bound": False}


def aggregate(per_episode: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Totals over a model's episodes: the headline figures of the report."""
    eps = list(per_episode)
    dist = sum(e["driving_distance_m"] for e in eps)
    collisions = sum(e["driving_collisions"] for e in eps)
    interventions = sum(e["interventions"] for e in eps)
    driving_s = sum(e["driving_s"] for e in eps)
    share = {k: (sum(e["level_share"][k] * e["driving_s"] for e in eps) / driving_s if driving_s else 0.0) for k in LEVEL_KEYS}
    return {
        "episodes": len(eps),
        "driving_distance_m": dist,
        "collisions": collisions,
        "interventions": interventions,
        "collisions_per_100m": (100.0 * collisions / dist) if dist > 0 else math.nan,
        # 95 % intervals (see server.closedloop.intervals): exact Poisson for rates, Wilson for the share
        "collisions_per_100m_ci": rate_per_100m(collisions, dist),
        "interventions_per_100m_ci": rate_per_100m(interventions, dist),
        "collision_free_share_ci": wilson_interval(sum(1 for e in eps if e["driving_collisions"] == 0), len(eps)),
        "mean_distance_between_collisions_m": _between(dist, collisions),
        "mean_distance_between_interventions_m": _between(dist, interventions),
        "time_stuck_s": sum(e["time_stuck_s"] for e in eps),
        "time_stuck_share": sum(e["time_stuck_s"] for e in eps) / max(sum(e.get("sim_s", 0.0) for e in eps), 1e-9),
        "takeover_s": sum(e.get("takeover_s", 0.0) for e in eps),
        "level_share": share,
        "speedup": float(np.median([e["speedup"] for e in eps if e.get("speedup")] or [math.nan])),
    }


def by_world(per_episode: Iterable[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """:func:`aggregate` per world kind (``preset``), in the order the kinds first appear: where a
    driver fails, not just how often."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for e in per_episode:
        groups.setdefault(str(e["preset"]), []).append(e)
    return {w: aggregate(eps) for w, eps in groups.items()}


CI_KEYS = ("collisions_per_100m_ci", "interventions_per_100m_ci", "collision_free_share_ci")


def comparisons(drivers: dict[str, dict[str, Any]], reference: str = "expert") -> dict[str, dict[str, bool]]:
    """For each driver but ``reference``: does it *differ* from it on each interval figure?

    Differ means the two 95 % intervals do not overlap; otherwise the suite cannot tell them apart.
    """
    if reference not in drivers:
        return {}
    ref = drivers[reference]["aggregate"]
    return {name: {k: differ(d["aggregate"][k], ref[k]) for k in CI_KEYS if k in d["aggregate"] and k in ref}
            for name, d in drivers.items() if name != reference}


INTERVAL_METHODS = METHODS
