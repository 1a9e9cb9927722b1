"""Where a collision touched the robot, and when its camera last saw that spot.

A one-frame policy can only avoid what a frame showed it. Each collision onset of an episode is
kept with the geom that was hit, the bearing of the contact point off the chassis's heading, and
how long before the contact that point was last inside the camera's field of view (looking back
along the episode's own trace of poses, from the camera's position, with the layout's walls and
obstacles in the way). The camera sits 0.16 m ahead of the centre, near the chassis's front edge,
so at the instant of contact almost every point is beside it; what tells a flank sweep from a
failure to react is how long ago the point left the view:

- seen within :data:`RECENT_S` before the contact: a frame showed it as the robot closed in;
- last seen longer ago, or not at all in the last :data:`LOOKBACK_S`: the robot turned or drove
  into something no recent frame showed (a corner that left the view, a person from behind).

The suite report counts both and draws the contact bearings as a polar histogram.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

from robot_agent.sim.noise import MAX_DEPTH_M
from robot_agent.sim.robot import CAMERA_FOV_DEG, CAMERA_POS

SECTOR_DEG = 30
"""Width of the bearing sectors the report's histogram counts (twelve around the robot)."""

LOOKBACK_S = 10.0
"""How far back along the trace a contact point is looked for in the camera's view."""

RECENT_S = 1.0
"""A point seen this recently was shown by a frame while the robot closed in (10 cm at 0.1 m/s)."""

VIEW_RANGE_M = MAX_DEPTH_M
"""The depth camera's range: a point farther than this is not in view."""


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def in_view(pose: tuple[float, float, float], point: tuple[float, float], fov_deg: float = CAMERA_FOV_DEG,
            layout: Any = None) -> bool:
    """Whether ``point`` is inside the camera's field of view from chassis ``pose``: within half the
    field of view off the camera's axis, within range, and (given a ``layout``) not behind a wall or
    obstacle. The point itself lies on a surface, so the last 5 cm of the line of sight are not checked."""
    x, y, yaw = pose
    cx, cy = x + CAMERA_POS[0] * math.cos(yaw), y + CAMERA_POS[0] * math.sin(yaw)
    dx, dy = point[0] - cx, point[1] - cy
    dist = math.hypot(dx, dy)
    if dist > VIEW_RANGE_M or abs(_wrap_deg(math.degrees(math.atan2(dy, dx) - yaw))) > fov_deg / 2:
        return False
    if layout is None or dist <= 0.05:
        return True
    return bool(layout.ray_free_length(cx, cy, math.atan2(dy, dx), 0.0, dist - 0.05) >= dist - 0.05 - 1e-9)


def describe(collision: dict[str, Any], driver: str, t_s: float, trace: Sequence[Any],
             fov_deg: float = CAMERA_FOV_DEG, layout: Any = None) -> dict[str, Any]:
    """One collision onset (:attr:`SimWorld.last_collision`) as the episode keeps it.

    ``driver`` is who drove the tick before the contact ("model", "expert", "mix" or "safety");
    ``t_s`` is the episode's clock at the tick that saw it; ``trace`` the episode's ticks so far
    (objects with ``t``, ``x``, ``y``, ``yaw``), newest last. ``bearing_deg`` is positive to the
    left; ``last_seen_s`` is None when the point was not in view in the last :data:`LOOKBACK_S`.
    """
    px, py = collision["contact_xy"]
    x, y, yaw = collision["pose"]
    out: dict[str, Any] = {"t": round(t_s, 3), "driver": driver, "hit": collision.get("hit", ""), "bearing_deg": None,
                           "last_seen_s": None}
    if not (math.isfinite(px) and math.isfinite(py)):
        return out
    out["bearing_deg"] = round(_wrap_deg(math.degrees(math.atan2(py - y, px - x) - yaw)), 1)
    if is_person(out):
        return out  # a person moves: where the contact point was earlier says nothing
    if in_view((x, y, yaw), (px, py), fov_deg, layout):
        out["last_seen_s"] = 0.0
        return out
    for tick in reversed(trace):
        if t_s - tick.t > LOOKBACK_S:
            break
        if in_view((tick.x, tick.y, tick.yaw), (px, py), fov_deg, layout):
            out["last_seen_s"] = round(max(t_s - tick.t, 0.0), 3)
            break
    return out


def is_person(contact: dict[str, Any]) -> bool:
    """Whether the contact was with one of the sim's people (geoms ``person<i>_body``/``_head``)."""
    return str(contact.get("hit", "")).startswith("person")


def summarize(contacts: list[dict[str, Any]], drivers: tuple[str, ...] = ("model", "expert", "mix")) -> dict[str, Any]:
    """Counts over the contacts a driver drove into (take-overs' own contacts left out).

    ``seen_recently``: walls and obstacles last in view within :data:`RECENT_S`; ``unseen``: the
    others (not since then, or never in :data:`LOOKBACK_S`); ``people``: contacts with people,
    counted apart because a person moves. ``sectors`` counts bearings off the heading in
    :data:`SECTOR_DEG` sectors centred on 0 (ahead), keyed by the sector's centre in degrees,
    positive to the left.
    """
    mine = [c for c in contacts if c.get("driver") in drivers and c.get("bearing_deg") is not None]
    sectors = {str(k): 0 for k in range(-180 + SECTOR_DEG, 181, SECTOR_DEG)}
    for c in mine:
        k = int(round(c["bearing_deg"] / SECTOR_DEG)) * SECTOR_DEG
        sectors[str(180 if k == -180 else k)] += 1
    static = [c for c in mine if not is_person(c)]
    recent = sum(1 for c in static if c.get("last_seen_s") is not None and c["last_seen_s"] <= RECENT_S)
    return {"contacts": len(mine), "seen_recently": recent, "unseen": len(static) - recent,
            "people": len(mine) - len(static), "sectors": sectors, "recent_s": RECENT_S, "lookback_s": LOOKBACK_S}
