"""The MuJoCo simulator: presets, determinism, camera geometry and noise, drive physics."""

from __future__ import annotations

import importlib.util
import math
import subprocess
import sys

import numpy as np
import pytest

if importlib.util.find_spec("mujoco") is None:
    pytest.skip("mujoco is not installed", allow_module_level=True)

from robot_agent.hardware.base import make_camera, make_drive  # noqa: E402
from robot_agent.sim import WORLD_PRESETS, build_sim  # noqa: E402
from robot_agent.sim.backend import SimCamera, SimDrive  # noqa: E402  (registers "sim")
from robot_agent.sim.mjcf import PERSON_RADIUS, layout_to_mjcf  # noqa: E402
from robot_agent.sim.noise import NoiseParams, SensorNoise  # noqa: E402
from robot_agent.sim.presets import PRESETS, make_layout  # noqa: E402
from robot_agent.sim.robot import CAMERA_POS, CHASSIS_RADIUS  # noqa: E402
from robot_agent.sim.world import SimWorld  # noqa: E402

WALL_X = 3.0  # inner face of empty_room's +x wall


def face_wall(world: SimWorld, distance: float) -> None:
    """Put the robot so that its camera's optical centre is ``distance`` from the +x wall."""
    world.set_pose(WALL_X - CAMERA_POS[0] - distance, 0.0, 0.0)


@pytest.fixture(scope="module")
def room():
    camera, drive, world = build_sim("empty_room", seed=0, noise=False)
    yield camera, drive, world
    camera.close()


def test_preset_names_match_generators():
    assert WORLD_PRESETS == list(PRESETS)
    assert len(WORLD_PRESETS) >= 5


def test_importing_the_package_does_not_import_mujoco():
    code = "import sys, robot_agent.sim; assert 'mujoco' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=".")


@pytest.mark.parametrize("preset", WORLD_PRESETS)
def test_every_preset_builds_renders_and_spawns_free(preset):
    camera, drive, world = build_sim(preset, seed=3)
    try:
        layout = world.layout
        x, y, _ = world.pose()
        assert layout.sdf(np.array([[x, y]]))[0] >= CHASSIS_RADIUS + 0.3
        for p in layout.people:
            assert layout.sdf(np.array([[p.x, p.y]]))[0] > PERSON_RADIUS
        drive.apply(0.1, 0.0)
        drive.advance(0.5)
        frame = camera.capture()
        assert frame.color.shape == (240, 240, 3) and frame.color.dtype == np.uint8
        assert frame.depth_mm.shape == (240, 240) and frame.depth_mm.dtype == np.uint16
        assert (frame.depth_mm > 0).mean() > 0.5
        assert frame.color.std() > 3  # not a blank image
        assert world.info()["preset"] == preset and world.info()["sim_time"] == pytest.approx(0.5)
    finally:
        camera.close()


def test_same_seed_same_world_other_seed_other_world():
    for preset in ("office", "apartment"):
        assert layout_to_mjcf(make_layout(preset, 7)) == layout_to_mjcf(make_layout(preset, 7))
        assert layout_to_mjcf(make_layout(preset, 7)) != layout_to_mjcf(make_layout(preset, 8))


def _run(preset: str, seed: int) -> tuple[list, list]:
    camera, drive, world = build_sim(preset, seed=seed)
    poses, frames = [], []
    try:
        for k in range(60):
            drive.apply(0.1, 0.3 * math.sin(k / 10))
            drive.advance(1 / 30)
            if k % 20 == 19:
                f = camera.capture()
                frames.append((f.color, f.depth_mm))
                poses.append(world.pose())
        poses.append(tuple(world.people_state()[0].ravel()))
    finally:
        camera.close()
    return poses, frames


def test_same_seed_and_actions_give_same_poses_and_images():
    poses_a, frames_a = _run("crowd", 4)
    poses_b, frames_b = _run("crowd", 4)
    assert poses_a == poses_b
    for (ca, da), (cb, db) in zip(frames_a, frames_b):
        np.testing.assert_array_equal(ca, cb)
        np.testing.assert_array_equal(da, db)


@pytest.mark.parametrize("distance", [0.4, 1.0, 2.0, 4.5])
def test_wall_at_known_distance_reads_within_2_percent(room, distance):
    camera, _, world = room
    face_wall(world, distance)
    depth = camera.noise.depth_mm(world.render()[1])
    centre = depth[110:130, 110:130].astype(float)
    assert np.all(np.abs(centre - distance * 1000) <= 0.02 * distance * 1000)
    # z-depth, not distance along the ray: the wall reads the same out to the image edges.
    band = depth[100:120].astype(float)
    assert np.all(np.abs(band - distance * 1000) <= 0.02 * distance * 1000)


def test_wall_distance_with_noise_on_stays_within_2_percent(room):
    _, _, world = room
    noisy = SimCamera(world, noise=True)
    face_wall(world, 2.0)
    world.advance(1 / 30)  # a fresh frame for this camera
    depth = noisy.capture().depth_mm[100:140, 100:140]
    valid = depth[depth > 0].astype(float)
    assert valid.size > 0.9 * depth.size
    assert abs(np.median(valid) - 2000) < 40
    assert 2.0 < valid.std() < 20.0  # Intel's formula: ~6 mm at 2 m


def test_depth_matches_mujoco_renderer(room):
    import mujoco

    _, _, world = room
    face_wall(world, 1.5)
    world.set_pose(0.5, 0.7, 0.6)  # a corner view: walls at many depths, floor
    _, z = world.render()
    ref_renderer = mujoco.Renderer(world.model, 240, 240)
    try:
        ref_renderer.update_scene(world.data, "d415")
        ref_renderer.enable_depth_rendering()
        ref = ref_renderer.render()
    finally:
        ref_renderer.close()
    near = ref < 10
    assert near.mean() > 0.9
    np.testing.assert_allclose(z[near], ref[near], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("size", [(240, 240), (320, 240)])
def test_depth_back_projects_onto_the_walls_with_the_reported_intrinsics(size):
    """Pixels + depth + intrinsics give 3D points that lie on the room's walls."""
    camera, _, world = build_sim("empty_room", seed=0, noise=False, width=size[0], height=size[1])
    try:
        yaw = 0.5
        world.set_pose(0.4, -0.8, yaw)
        depth = camera.capture().depth_mm.astype(float) / 1000
        k = camera.intrinsics
        v, u = np.mgrid[0:k.height, 0:k.width]
        rows = slice(k.height // 2 - 20, k.height // 2)  # above the floor, below the ceiling
        z, right = depth[rows], (u[rows] - k.cx) / k.fx * depth[rows]
        cx, cy, _ = world.data.cam_xpos[0]
        wx = cx + z * math.cos(yaw) + right * math.sin(yaw)
        wy = cy + z * math.sin(yaw) - right * math.cos(yaw)
        on_wall = np.minimum.reduce([abs(wx - 3), abs(wx + 3), abs(wy - 3), abs(wy + 3)])
        assert (z > 0).all() and on_wall.max() < 0.01
        assert (abs(wy - 3) < 0.01).any() and (abs(wx - 3) < 0.01).any()  # the corner is in view
    finally:
        camera.close()


def test_depth_is_zero_closer_than_16cm(room):
    camera, _, world = room
    face_wall(world, 0.1)  # overlapping the wall is fine for a render-only check
    depth = camera.noise.depth_mm(world.render()[1])
    assert (depth[100:140, 100:140] == 0).all()


def test_noise_model_zeroes_out_of_range_and_grows_with_distance():
    z = np.full((240, 240), 2.0, np.float32)
    z[:, :20] = 0.1
    z[:, 20:40] = 0.159
    z[:, 40:60] = 12.0
    z[:, 60:80] = 40.0
    z[:, 80:100] = 9.5
    for enabled in (False, True):
        mm = SensorNoise(240, 240, 188.4, NoiseParams(enabled=enabled, occlusion=False), seed=1).depth_mm(z)
        assert (mm[:, :80] == 0).all()
        assert (mm[:, 80:100] > 0).mean() > 0.9 and (mm[:, 80:100] <= 10000).all()
    noise = SensorNoise(240, 240, 188.4, NoiseParams(occlusion=False), seed=1)
    near = noise.depth_mm(np.full((240, 240), 1.0, np.float32)).astype(float)
    far = noise.depth_mm(np.full((240, 240), 4.0, np.float32)).astype(float)
    s_near, s_far = near[near > 0].std(), far[far > 0].std()
    assert 10 < s_far / s_near < 22  # quadratic: (4 / 1)^2 = 16
    assert abs(s_far - 4.0**2 * 0.08 / (1005 * 0.055) * 1000) < 5


def test_stereo_occlusion_band_left_of_near_object():
    z = np.full((240, 240), 3.0, np.float32)
    z[:, 120:160] = 1.0
    params = NoiseParams(subpixel=0.0, dropout=0.0, far_dropout=0.0, color_sigma=0.0)
    mm = SensorNoise(240, 240, 188.4, params, seed=0).depth_mm(z)
    band = 188.4 * 0.055 * (1 / 1.0 - 1 / 3.0)  # ~6.9 px of disparity difference
    invalid_cols = np.nonzero((mm == 0).all(axis=0))[0]
    assert set(invalid_cols) <= set(range(100, 120))
    assert abs(len(invalid_cols) - band) <= 1.5
    assert (mm[:, 160:] > 0).all()


def test_capture_is_stamped_with_sim_time_and_rate_limited():
    from robot_agent.sim import build_sim

    camera, drive, world = build_sim("empty_room", 0, realtime=False, noise=False)
    a = camera.capture()
    assert camera.capture() is a  # no time passed: same frame
    drive.advance(1 / 30)
    b = camera.capture()
    assert b.capture_ns - a.capture_ns == pytest.approx(1e9 / 30, abs=1e5)
    assert b.capture_ns == world.start_wall_ns + round(world.sim_time * 1e9)
    fov = 2 * math.degrees(math.atan(120 / camera.intrinsics.fx))
    assert fov == pytest.approx(65.0) and camera.intrinsics.cx == 119.5
    camera.close()


def test_realtime_capture_is_stamped_with_the_wall_clock(room):
    import time

    camera, drive, world = room
    t0 = time.time_ns()
    frame = camera.capture()
    assert t0 <= frame.capture_ns <= time.time_ns()


def test_robot_drives_forward_at_commanded_speed(room):
    _, drive, world = room
    world.set_pose(-2.0, 0.0, 0.0)
    drive.apply(0.1, 0.0)
    drive.advance(1.0)
    x0 = world.pose()[0]
    drive.advance(3.0)
    assert (world.pose()[0] - x0) / 3.0 == pytest.approx(0.1, rel=0.05)
    assert abs(world.pose()[1]) < 0.01
    assert not world.in_collision and not world.stuck


@pytest.mark.parametrize("angular", [0.3, -0.2, 0.1])
def test_robot_turns_at_commanded_rate(room, angular):
    _, drive, world = room
    world.set_pose(0.0, 0.0, 0.0)
    drive.apply(0.1, angular)
    drive.advance(1.0)
    yaw0 = world.pose()[2]
    drive.advance(4.0)
    rate = (world.pose()[2] - yaw0) / 4.0
    assert rate == pytest.approx(angular, rel=0.1)


def test_driving_into_a_wall_is_a_collision_and_gets_stuck(room):
    _, drive, world = room
    face_wall(world, 1.0)
    before = world.collisions
    drive.apply(0.1, 0.0)
    drive.advance(12.0)
    status = drive.status()
    assert status.collisions == before + 1
    assert status.in_collision and status.extra["stuck"]
    assert status.extra["last_hit"].startswith("wall")
    assert status.pose[0] < WALL_X - CHASSIS_RADIUS + 0.01  # pushed, not through
    drive.apply(-0.1, 0.0)  # back off: contact ends ...
    drive.advance(2.0)
    assert not drive.status().in_collision
    drive.apply(0.1, 0.0)  # ... and a new push is a new onset
    drive.advance(4.0)
    assert drive.status().collisions == before + 2


def test_people_walk_and_stay_out_of_obstacles():
    world = SimWorld("crowd", seed=2)
    start = world.people_state()[0]
    for _ in range(100):
        world.advance(0.1)
        pos = world.people_state()[0]
        assert (world.layout.sdf(pos) > PERSON_RADIUS - 0.05).all()
    moved = np.linalg.norm(world.people_state()[0] - start, axis=1)
    assert (moved > 0.5).sum() >= len(moved) // 2
    assert world._renderer is None  # stepping never needed a renderer


def test_lighting_differs_between_worlds_and_changes_over_time():
    plan = make_layout("dark_hall", 1).lighting
    assert plan.kind == "dark"
    assert not np.allclose(plan.at(0.0)[0], plan.at(20.0)[0])
    means = {}
    for preset in ("empty_room", "dark_hall"):
        camera, _, world = build_sim(preset, seed=1, noise=False)
        means[preset] = camera.capture().color.mean()
        camera.close()
    assert means["dark_hall"] < 0.6 * means["empty_room"]


def test_registry_builds_camera_and_drive_on_one_world():
    drive = make_drive("sim", preset="empty_room", seed=0)
    camera = make_camera("sim", world=drive.world, noise=False)
    try:
        assert isinstance(drive, SimDrive) and camera.world is drive.world
        drive.apply(0.1, 0.0)
        drive.advance(1 / 30)
        assert camera.capture().depth_mm.max() > 0
    finally:
        camera.close()
        drive.close()


def _frames(deferred: bool, n: int = 4) -> list:
    camera, drive, world = build_sim("crowd", seed=5, realtime=False, noise=True)
    frames = []
    for _ in range(n):
        frames.append(camera.capture_deferred() if deferred else camera.capture())
        drive.apply(0.2, 0.3)
        drive.advance(1 / 30)
    return frames, camera


def test_deferred_noise_gives_the_same_frames_whichever_thread_finishes_them():
    from concurrent.futures import ThreadPoolExecutor

    now, cam_a = _frames(False)
    later, cam_b = _frames(True)
    # The old order: noise drawn and applied on the capturing thread, color first, then depth.
    camera, drive, world = build_sim("crowd", seed=5, realtime=False, noise=True)
    old = []
    for _ in range(4):
        rgb, z = world.render()
        old.append((camera.noise.color(rgb), camera.noise.depth_mm(z)))
        drive.apply(0.2, 0.3)
        drive.advance(1 / 30)
    # Finished on other threads, newest first and depth before color.
    with ThreadPoolExecutor(3) as pool:
        depth = list(pool.map(lambda f: f.depth_mm, later[::-1]))[::-1]
        color = list(pool.map(lambda f: f.color, later[::-1]))[::-1]
    for f, c, d, (oc, od) in zip(now, color, depth, old):
        np.testing.assert_array_equal(f.color, c)
        np.testing.assert_array_equal(f.depth_mm, d)
        np.testing.assert_array_equal(oc, c)
        np.testing.assert_array_equal(od, d)
    assert later[0].color is later[0].color  # finished once
    assert not np.array_equal(color[0], color[1]) and (depth[0] == 0).any()  # noisy, and moving
    for c in (cam_a, cam_b, camera):
        c.close()
