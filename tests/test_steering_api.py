"""``GET /api/steering`` answers the Python definitions of the steering levels and keyboard."""

from __future__ import annotations

from typing import Any

import httpx

from robot_agent.safety import ANGULAR_STEP, LINEAR_SPEED, STEERING_LEVELS, level_key, quantize_angular
from server.link.control import KEY_BINDINGS, LEVELS, level_to_twist


def test_steering_route_answers_the_python_levels_and_keys(live_server: Any) -> None:
    with httpx.Client(base_url=live_server.url, timeout=5) as http:
        r = http.get("/api/steering")
    assert r.status_code == 200
    st = r.json()
    assert [lv["angular"] for lv in st["levels"]] == list(STEERING_LEVELS)
    assert [lv["index"] for lv in st["levels"]] == list(LEVELS)
    assert [lv["key"] for lv in st["levels"]] == [level_key(a) for a in STEERING_LEVELS]
    assert st["levels"][0] == {"index": -3, "angular": -0.3, "key": "-0.3"}
    # An index sent as a ``level`` intent drives at that level's angular velocity.
    for lv in st["levels"]:
        assert quantize_angular(level_to_twist(lv["index"], going=True)[1]) == lv["angular"]
    assert st["angular_step"] == ANGULAR_STEP and st["linear_speed"] == LINEAR_SPEED
    assert [(b["intent"], tuple(b["codes"]), b["help"]) for b in st["keyboard"]] == list(KEY_BINDINGS)
