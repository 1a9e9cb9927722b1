"""The simulated robot: a TurtleBot2 (Kobuki base) with a RealSense D415 on top.

The body is driven through physics: two hinged wheels with velocity actuators that have a
torque limit, plus two frictionless casters. The wheels collide as spheres of the wheel
radius: one contact point each, like a thin rubber tyre, which keeps turning-rate tracking
within a few percent (a cylinder's two edge contacts scrub and lose ~10%). Nothing teleports the chassis, so the robot
slips, stalls and gets stuck against a wall the way a real one does.

Geometry (metres) follows the Kobuki datasheet closely enough for the purpose:
chassis diameter 0.354, wheel radius 0.035, wheel separation 0.230, total height ~0.42.
"""

from __future__ import annotations

import math

CHASSIS_RADIUS = 0.177
"""Radius of the round chassis (Kobuki: 354 mm diameter)."""
CHASSIS_HEIGHT = 0.42
"""Height of the top plate; anything lower than this can hit the robot."""
WHEEL_RADIUS = 0.035
"""Driven wheel radius (Kobuki: 70 mm wheels)."""
WHEEL_BASE = 0.230
"""Distance between the two driven wheels' contact points."""
CASTER_RADIUS = 0.0175
MAX_WHEEL_SPEED = 20.0
"""Wheel speed limit in rad/s (0.7 m/s at the rim, the Kobuki's top speed)."""
WHEEL_TORQUE_LIMIT = 0.6
"""Motor torque limit in N*m per wheel: enough to climb nothing, too little to push a wall."""

CAMERA_POS = (0.16, 0.0, 0.30)
"""Optical centre of the depth camera in the chassis frame (x forward, z up)."""
CAMERA_FOV_DEG = 65.0
"""Horizontal (and, for the square 240x240 image, vertical) field of view, like a D415."""

ROBOT_BODY = "robot"
CHASSIS_GEOMS = ("chassis", "deck")
"""Geoms whose contacts with anything but the floor count as a collision."""
CAMERA_NAME = "d415"

# Collision bit masks: bit 0 = floor and running gear, bit 1 = chassis vs obstacles.
FLOOR_BITS = 1
BODY_BITS = 2


def wheel_speeds(linear: float, angular: float) -> tuple[float, float]:
    """Left and right wheel angular speeds (rad/s) for a body twist (m/s, rad/s).

    Standard differential-drive kinematics, clipped to the motor limit while keeping the
    ratio between the two wheels, so that a turn stays a turn when saturated.
    """
    left = (linear - angular * WHEEL_BASE / 2.0) / WHEEL_RADIUS
    right = (linear + angular * WHEEL_BASE / 2.0) / WHEEL_RADIUS
    peak = max(abs(left), abs(right))
    if peak > MAX_WHEEL_SPEED:
        left, right = left * MAX_WHEEL_SPEED / peak, right * MAX_WHEEL_SPEED / peak
    return left, right


def camera_fovy_deg(width: int, height: int) -> float:
    """MuJoCo's vertical FOV for a horizontal FOV of CAMERA_FOV_DEG and square pixels."""
    half = math.radians(CAMERA_FOV_DEG) / 2
    return math.degrees(2 * math.atan(math.tan(half) * height / width))


def robot_mjcf(x: float, y: float, yaw: float, width: int = 240, height: int = 240) -> str:
    """MJCF body of the robot at a spawn pose, camera set for the image size; goes inside
    ``<worldbody>``."""
    qw, qz = math.cos(yaw / 2.0), math.sin(yaw / 2.0)
    r, cr = WHEEL_RADIUS, CASTER_RADIUS
    cx, cy, cz = CAMERA_POS
    half_base = WHEEL_BASE / 2.0
    # The MuJoCo camera looks down its -z axis with +y up: x-axis = robot's -y (right),
    # y-axis = robot's +z (up), so the image is the forward view.
    return f"""
    <body name="{ROBOT_BODY}" pos="{x:.4f} {y:.4f} 0.0" quat="{qw:.6f} 0 0 {qz:.6f}">
      <freejoint name="robot_root"/>
      <geom name="chassis" type="cylinder" size="{CHASSIS_RADIUS} 0.05" pos="0 0 0.065"
            mass="2.4" rgba="0.15 0.15 0.17 1" priority="1" friction="0.3 0.005 0.0001" contype="{BODY_BITS}" conaffinity="{BODY_BITS}"/>
      <geom name="deck" type="cylinder" size="0.15 0.15" pos="0 0 0.27" mass="1.6"
            rgba="0.3 0.3 0.32 1" priority="1" friction="0.3 0.005 0.0001" contype="{BODY_BITS}" conaffinity="{BODY_BITS}"/>
      <geom name="caster_front" type="sphere" size="{cr}" pos="0.13 0 {cr}" mass="0.05"
            condim="1" priority="1" friction="0 0 0" contype="{FLOOR_BITS}" conaffinity="{FLOOR_BITS}"/>
      <geom name="caster_back" type="sphere" size="{cr}" pos="-0.13 0 {cr}" mass="0.05"
            condim="1" priority="1" friction="0 0 0" contype="{FLOOR_BITS}" conaffinity="{FLOOR_BITS}"/>
      <camera name="{CAMERA_NAME}" pos="{cx} {cy} {cz}" xyaxes="0 -1 0 0 0 1" fovy="{camera_fovy_deg(width, height):.6f}"/>
      <body name="wheel_l" pos="0 {half_base} {r}">
        <joint name="wheel_l" type="hinge" axis="0 1 0" damping="0.001"/>
        <geom name="wheel_l" type="sphere" size="{r}" mass="0.15"
              friction="1.2 0.01 0.001" rgba="0.05 0.05 0.05 1"
              contype="{FLOOR_BITS}" conaffinity="{FLOOR_BITS}"/>
      </body>
      <body name="wheel_r" pos="0 {-half_base} {r}">
        <joint name="wheel_r" type="hinge" axis="0 1 0" damping="0.001"/>
        <geom name="wheel_r" type="sphere" size="{r}" mass="0.15"
              friction="1.2 0.01 0.001" rgba="0.05 0.05 0.05 1"
              contype="{FLOOR_BITS}" conaffinity="{FLOOR_BITS}"/>
      </body>
    </body>"""


def robot_actuators_mjcf() -> str:
    """The two wheel velocity servos with a torque limit; goes inside ``<actuator>``."""
    lim = WHEEL_TORQUE_LIMIT
    return f"""
    <velocity name="wheel_l" joint="wheel_l" kv="0.15" ctrlrange="{-MAX_WHEEL_SPEED} {MAX_WHEEL_SPEED}"
              forcerange="{-lim} {lim}" forcelimited="true"/>
    <velocity name="wheel_r" joint="wheel_r" kv="0.15" ctrlrange="{-MAX_WHEEL_SPEED} {MAX_WHEEL_SPEED}"
              forcerange="{-lim} {lim}" forcelimited="true"/>"""
