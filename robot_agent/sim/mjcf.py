"""Turn a :class:`Layout` into an MJCF string: the one place that writes MuJoCo XML.

Rendering settings chosen for speed on a software (llvmpipe) renderer: no shadows, no
multisampling, no reflections, small textures. ``statistic extent`` is pinned so that the
near and far clip planes are known in metres (MuJoCo scales ``znear``/``zfar`` by it).
"""

from __future__ import annotations

from robot_agent.sim.layout import Layout, Shape
from robot_agent.sim.robot import BODY_BITS, FLOOR_BITS, robot_actuators_mjcf, robot_mjcf

TIMESTEP = 1.0 / 300.0
"""Physics step (s): 10 substeps per 30 Hz frame; stable with the implicitfast integrator."""
EXTENT = 10.0
ZNEAR_M = 0.01
ZFAR_M = 40.0
PERSON_RADIUS = 0.2
PERSON_HEIGHT = 1.7


def _f(*v: float) -> str:
    return " ".join(f"{x:.4g}" for x in v)


def _asset(layout: Layout) -> str:
    out = []
    for m in layout.materials:
        kind = "2d"
        out.append(f'<texture name="tex_{m.name}" type="{kind}" builtin="{m.builtin}" rgb1="{_f(*m.rgb1)}" '
                   f'rgb2="{_f(*m.rgb2)}" width="64" height="64"/>')
        uniform = ' texuniform="true"' if m.name == "floor" else ""
        out.append(f'<material name="{m.name}" texture="tex_{m.name}" texrepeat="{_f(m.repeat, m.repeat)}"'
                   f'{uniform} specular="{m.specular:.3g}" reflectance="0"/>')
    out.append('<material name="skin" rgba="0.8 0.65 0.55 1" specular="0.1"/>')
    return "\n    ".join(out)


def _shape(i: int, s: Shape) -> str:
    bits = f'contype="{BODY_BITS}" conaffinity="{BODY_BITS}"'
    name = f'{"wall" if s.wall else "obs"}{i}'
    yaw = f' euler="0 0 {s.yaw:.5f}"' if s.yaw else ""
    if s.kind == "box":
        hx, hy, hz = s.size
        return f'<geom name="{name}" type="box" size="{_f(hx, hy, hz)}" pos="{_f(s.x, s.y, hz)}"{yaw} material="{s.material}" {bits}/>'
    if s.kind == "cylinder":
        r, hz = s.size
        return f'<geom name="{name}" type="cylinder" size="{_f(r, hz)}" pos="{_f(s.x, s.y, hz)}" material="{s.material}" {bits}/>'
    if s.kind == "sphere":
        r = s.size[0]
        return f'<geom name="{name}" type="sphere" size="{_f(r)}" pos="{_f(s.x, s.y, r)}" material="{s.material}" {bits}/>'
    r, half = s.size
    return f'<geom name="{name}" type="capsule" size="{_f(r, half)}" pos="{_f(s.x, s.y, r + half)}" material="{s.material}" {bits}/>'


def _person(i: int, x: float, y: float, shirt: tuple[float, float, float]) -> str:
    """A person as a mocap body: a capsule torso-and-legs and a sphere head."""
    r, h = PERSON_RADIUS, PERSON_HEIGHT
    half = (h - 0.24 - 2 * r) / 2  # capsule straight part; head (r 0.11) on top
    bits = f'contype="{BODY_BITS}" conaffinity="{BODY_BITS}"'
    return (f'<body name="person{i}" mocap="true" pos="{_f(x, y, 0)}">'
            f'<geom name="person{i}_body" type="capsule" size="{_f(r, half)}" pos="0 0 {r + half:.4g}" '
            f'rgba="{_f(*shirt)} 1" {bits}/>'
            f'<geom name="person{i}_head" type="sphere" size="0.11" pos="0 0 {h - 0.11:.4g}" material="skin" {bits}/>'
            f'</body>')


def _light(i: int, layout: Layout) -> str:
    light = layout.lights[i]
    diffuse = layout.lighting.at(0.0)[0][i]
    return (f'<light name="light{i}" pos="{_f(*light.pos)}" dir="{_f(*light.direction)}" '
            f'diffuse="{_f(*diffuse)}" specular="0.1 0.1 0.1" cutoff="{light.spot_cutoff:.3g}" '
            f'attenuation="1 0.02 0.005" castshadow="false"/>')


def layout_to_mjcf(layout: Layout, width: int = 240, height: int = 240) -> str:
    """The whole world as MJCF: floor, ceiling, walls, obstacles, people, lights, robot."""
    x0, x1, y0, y1 = layout.bounds
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    hx, hy = (x1 - x0) / 2 + 0.5, (y1 - y0) / 2 + 0.5
    ambient = layout.lighting.at(0.0)[1]
    shapes = "\n    ".join(_shape(i, s) for i, s in enumerate(layout.shapes))
    people = "\n    ".join(_person(i, p.x, p.y, p.shirt) for i, p in enumerate(layout.people))
    lights = "\n    ".join(_light(i, layout) for i in range(len(layout.lights)))
    sx, sy, syaw = layout.spawn
    return f"""<mujoco model="steerlab-{layout.preset}-{layout.seed}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP!r}" integrator="implicitfast"/>
  <statistic extent="{EXTENT}" center="{_f(cx, cy, 1.0)}"/>
  <visual>
    <global offwidth="{width}" offheight="{height}"/>
    <quality shadowsize="0" offsamples="0" numslices="16" numstacks="8"/>
    <map znear="{ZNEAR_M / EXTENT:.6g}" zfar="{ZFAR_M / EXTENT:.6g}"/>
    <headlight ambient="{_f(ambient, ambient, ambient)}" diffuse="{_f(*(3 * [layout.lighting.head_diffuse]))}" specular="0 0 0"/>
    <rgba haze="0 0 0 1"/>
  </visual>
  <asset>
    {_asset(layout)}
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="{_f(hx, hy, 1.0)}" pos="{_f(cx, cy, 0)}" material="floor"
          contype="{FLOOR_BITS}" conaffinity="{FLOOR_BITS}" friction="1 0.005 0.0001"/>
    <geom name="ceiling" type="box" size="{_f(hx, hy, 0.05)}" pos="{_f(cx, cy, layout.ceiling + 0.05)}"
          material="wall" group="2" contype="0" conaffinity="0"/>
    {shapes}
    {people}
    {lights}
    {robot_mjcf(sx, sy, syaw, width, height)}
  </worldbody>
  <actuator>{robot_actuators_mjcf()}
  </actuator>
</mujoco>
"""
