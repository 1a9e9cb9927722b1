"""``GET /api/steering``: the steering levels, their histogram keys, the speed and the keyboard.

The levels are defined once, in :mod:`robot_agent.safety` (the agent quantizes to them), and the
keyboard next to the control intents (:data:`server.link.control.KEY_BINDINGS`); the web UI
draws its steering scale, label histograms, relabel choices and keyboard help from this answer,
so it holds no copy of them.
"""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel

from robot_agent.safety import ANGULAR_STEP, LINEAR_SPEED, STEERING_LEVELS, level_key, level_of
from server.link.control import KEY_BINDINGS

router = APIRouter(prefix="/api/steering", tags=["steering"])


class SteeringLevel(BaseModel):
    index: int
    """The level as the control socket's ``level`` intent takes it, -3..3; positive turns left."""
    angular: float
    """rad/s (counter-clockwise positive)."""
    key: str
    """The level's key in label histograms, ``"-0.3"``..``"0.3"``."""


class KeyBinding(BaseModel):
    intent: str
    """The control socket intent the keys send (``estop`` is the socket's emergency stop)."""
    codes: list[str]
    """``KeyboardEvent.code`` values."""
    help: str


class Steering(BaseModel):
    levels: list[SteeringLevel]
    """From the hardest right turn to the hardest left."""
    angular_step: float
    """rad/s between two levels."""
    linear_speed: float
    """m/s forward while going."""
    keyboard: list[KeyBinding]


def steering() -> Steering:
    """The steering levels and keyboard as the UI reads them (built from the Python definitions)."""
    return Steering(
        levels=[SteeringLevel(index=level_of(lv), angular=lv, key=level_key(lv)) for lv in STEERING_LEVELS],
        angular_step=ANGULAR_STEP,
        linear_speed=LINEAR_SPEED,
        keyboard=[KeyBinding(intent=i, codes=list(codes), help=h) for i, codes, h in KEY_BINDINGS],
    )


@router.get("")
def get_steering() -> Steering:
    """The steering levels (index, rad/s, histogram key), the step, the speed and the keyboard."""
    return steering()
