"""Where collisions touched the robot, and when its camera last saw the spot (server.closedloop.contacts)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from robot_agent.sim.world import SimWorld
from server.closedloop.contacts import RECENT_S, describe, in_view, summarize


@pytest.fixture(scope="module")
def room() -> object:
    """empty_room: a 6 x 6 m box centred on the origin, walls' inner faces at +-3 m."""
    world = SimWorld("empty_room", 0)
    try:
        yield world.layout
    finally:
        world.close()


def test_a_point_is_in_view_only_ahead_within_the_field_of_view_and_not_behind_a_wall(room: object) -> None:
    pose = (0.0, 0.0, 0.0)
    assert in_view(pose, (1.0, 0.0), layout=room)
    assert in_view(pose, (1.0, 0.5), layout=room)  # 25 degrees off the camera's axis
    assert not in_view(pose, (1.0, 0.8), layout=room)  # 37 degrees: outside the 65 degree view
    assert not in_view(pose, (-1.0, 0.0), layout=room)  # behind
    assert in_view(pose, (3.5, 0.0))  # beyond the wall: in the view's cone...
    assert not in_view(pose, (3.5, 0.0), layout=room)  # ...but the wall is in the way


def _straight_trace(seconds: float, rate_hz: float = 10.0) -> list[SimpleNamespace]:
    """A robot driving +x at 0.1 m/s, reaching the origin at t = seconds."""
    n = int(seconds * rate_hz)
    return [SimpleNamespace(t=i / rate_hz, x=0.1 * (i / rate_hz - seconds), y=0.0, yaw=0.0) for i in range(n)]


def test_a_head_on_contact_is_in_view_and_a_flank_contact_left_the_view_seconds_before(room: object) -> None:
    trace = _straight_trace(8.0)
    ahead = describe({"contact_xy": (0.177, 0.0), "pose": (0.0, 0.0, 0.0), "hit": "obstacle3"}, "model", 8.0, trace, layout=room)
    assert ahead["bearing_deg"] == 0.0 and ahead["last_seen_s"] == 0.0 and ahead["driver"] == "model"
    # 59 degrees to the left of the heading: the camera, 0.16 m ahead of the centre, last had it at the
    # edge of its 65 degrees when the centre was 0.31 m back, about 3.1 s before at 0.1 m/s.
    flank = describe({"contact_xy": (0.09, 0.15), "pose": (0.0, 0.0, 0.0), "hit": "wall_n"}, "model", 8.0, trace, layout=room)
    assert flank["bearing_deg"] == pytest.approx(59.0, abs=0.5)
    assert flank["last_seen_s"] == pytest.approx(3.1, abs=0.15)
    still = [SimpleNamespace(t=i / 10, x=0.0, y=0.0, yaw=0.0) for i in range(80)]  # it never faced that way
    behind = describe({"contact_xy": (-0.177, 0.0), "pose": (0.0, 0.0, 0.0), "hit": "wall_w"}, "model", 8.0, still, layout=room)
    assert behind["last_seen_s"] is None and abs(behind["bearing_deg"]) == 180.0
    person = describe({"contact_xy": (0.0, -0.177), "pose": (0.0, 0.0, 0.0), "hit": "person2_body"}, "model", 8.0, trace,
                      layout=room)
    assert person["bearing_deg"] == -90.0 and person["last_seen_s"] is None
    unknown = describe({"contact_xy": (math.nan, math.nan), "pose": (0.0, 0.0, 0.0), "hit": ""}, "model", 8.0, trace)
    assert unknown["bearing_deg"] is None

    s = summarize([ahead, flank, behind, person, unknown, {**flank, "driver": "safety"}])
    assert s["contacts"] == 4  # the unknown point and the take-over's own contact are left out
    assert (s["seen_recently"], s["unseen"], s["people"]) == (1, 2, 1)
    assert s["sectors"]["0"] == 1 and s["sectors"]["60"] == 1 and s["sectors"]["180"] == 1 and s["sectors"]["-90"] == 1
    assert sum(s["sectors"].values()) == 4 and s["recent_s"] == RECENT_S
