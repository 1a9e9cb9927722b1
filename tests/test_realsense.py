"""RealSense backend: pure intrinsics/clock math, and the real SDK path through a software_device."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from robot_agent.backends.clock import MS, ClockMapper
from robot_agent.backends.errors import DeviceUnavailable
from robot_agent.backends.imaging import center_crop_box, crop_resize_depth, crop_resize_intrinsics, depth_to_mm
from robot_agent.protocol import Intrinsics

# ------------------------------------------------------------------------------ pure parts


def _project(intr: Intrinsics, p: tuple[float, float, float]) -> tuple[float, float]:
    x, y, z = p
    return intr.fx * x / z + intr.cx, intr.fy * y / z + intr.cy


@pytest.mark.parametrize("size", [(640, 480), (848, 480), (480, 640), (240, 240), (1280, 720)])
def test_crop_resize_intrinsics_moves_points_like_the_pixels(size: tuple[int, int]) -> None:
    w, h = size
    src = Intrinsics(w, h, 615.3, 614.9, w / 2 + 3.7, h / 2 - 2.1)
    out, box = crop_resize_intrinsics(src)
    assert (out.width, out.height) == (240, 240) and box.w == box.h == min(w, h)
    for p in [(0.0, 0.0, 1.0), (0.2, -0.1, 1.5), (-0.3, 0.25, 2.0)]:
        u, v = _project(src, p)
        # Where that source pixel lands after cropping and scaling (pixel centres at integers).
        s = 240 / box.w
        expected = ((u - box.x0 + 0.5) * s - 0.5, (v - box.y0 + 0.5) * s - 0.5)
        assert _project(out, p) == pytest.approx(expected)


def test_crop_box_and_depth_resize_keep_values() -> None:
    assert center_crop_box(640, 480) == type(center_crop_box(640, 480))(80, 0, 480, 480)
    assert center_crop_box(640, 480, 320, 240) == type(center_crop_box(1, 1))(0, 0, 640, 480)
    depth = np.zeros((480, 640), np.uint16)
    depth[:, :320] = 1000
    depth[:, 320:] = 3000
    depth[::2, ::2] = 0  # holes: nearest sampling never blends them into neighbours
    out = crop_resize_depth(depth, center_crop_box(640, 480))
    assert out.shape == (240, 240) and set(np.unique(out)) <= {0, 1000, 3000}
    assert depth_to_mm(np.array([[1.5, np.nan, -1.0, 70.0]], np.float32), 1.0).tolist() == [[1500, 0, 0, 0]]
    assert depth_to_mm(np.array([[100]], np.uint16), 0.0001).tolist() == [[10]]


def test_clock_hardware_domain_takes_least_delayed_frame_and_resets() -> None:
    rng = np.random.default_rng(0)
    clock = ClockMapper(window_ns=2_000 * MS)
    epoch = 1_765_000_000_000 * MS  # wall time when the device clock read 0
    errors = []
    for k in range(300):
        hw_ms = 5_000.0 + k * 33.333
        delay = int(rng.uniform(2, 30) * MS)
        true_wall = epoch + int(hw_ms * MS)
        got = clock.to_wall_ns(hw_ms, "hardware_clock", true_wall + delay)
        errors.append(got - true_wall)
    # Never later than the arrival and, once a few frames are in, within the minimum delay + jitter.
    assert all(0 <= e <= 30 * MS for e in errors)
    assert max(errors[50:]) <= 5 * MS and np.mean(errors[50:]) < 3 * MS  # true minimum delay is 2 ms
    # Device clock jumps back (wrap-around or replug): a fresh estimate, not a frame 71 min off.
    got = clock.to_wall_ns(10.0, "hardware_clock", epoch + 7 * 60_000 * MS)
    assert clock.resets == 1 and got == epoch + 7 * 60_000 * MS
    # Global time is already wall time; a wildly wrong one falls back to the estimate.
    now = time.time_ns()
    assert clock.to_wall_ns(now / MS - 12.0, "global_time", now) == pytest.approx(now - 12 * MS, abs=1000)
    assert abs(clock.to_wall_ns(42.0, "global_time", now) - now) < MS


# ------------------------------------------------------------------------------ SDK path

try:
    import pyrealsense2 as rs
except ImportError:  # no wheel for this platform (PyPI has x86_64 and macOS ones only)
    rs = None
from robot_agent.backends.realsense import RealSenseCamera  # noqa: E402  (imports pyrealsense2 lazily)

# A platform without a wheel skips; CI (x86_64 Linux, where the test extra installs it) never does.
needs_sdk = pytest.mark.skipif(rs is None and not os.environ.get("CI"), reason="pyrealsense2 is not installed (pip install pyrealsense2)")

W, H, FPS = 640, 480, 30
GAP_MS = 1000 / FPS


def _intrinsics(fx: float):
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = W, H, fx, fx, 320.0, 240.0
    i.model, i.coeffs = rs.distortion.none, [0.0] * 5
    return i


class SoftwareSource:
    """A synthetic D415: a software_device with a depth and a color sensor and a syncer.

    Depth has a wider field of view than color (fx 380 vs 600) and holds a step: 1.0 m in
    the left half, 2.0 m in the right half, so alignment to color is visible in the result.
    Each ``wait`` pushes the next pair of frames; ``plugged.clear()`` stops the frames (the
    SDK's wait then times out, as with a pulled cable) and makes reopening fail.
    """

    def __init__(self, plugged: threading.Event, domain: str, opened: list) -> None:
        self.plugged, self.domain, self.k = plugged, getattr(rs.timestamp_domain, domain), 0
        opened.append(self)

    def open(self) -> None:
        if not self.plugged.is_set():
            raise RuntimeError("No device connected")
        dev = rs.software_device()
        self.dsens, self.csens = dev.add_sensor("Depth"), dev.add_sensor("Color")
        ds, cs = rs.video_stream(), rs.video_stream()
        for s, t, uid, bpp, fmt, fx in ((ds, rs.stream.depth, 0, 2, rs.format.z16, 380.0), (cs, rs.stream.color, 1, 3, rs.format.rgb8, 600.0)):
            s.type, s.index, s.uid, s.width, s.height, s.fps, s.bpp, s.fmt = t, 0, uid, W, H, FPS, bpp, fmt
            s.intrinsics = _intrinsics(fx)
        self.dprof = rs.video_stream_profile(self.dsens.add_video_stream(ds))
        self.cprof = rs.video_stream_profile(self.csens.add_video_stream(cs))
        self.dsens.add_read_only_option(rs.option.depth_units, 0.001)
        ext = rs.extrinsics()
        ext.rotation, ext.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0.0, 0.0, 0.0]
        self.dprof.register_extrinsics_to(self.cprof, ext)
        dev.create_matcher(rs.matchers.default)
        self.sync = rs.syncer(100)
        self.dsens.open(self.dprof)
        self.csens.open(self.cprof)
        self.dsens.start(self.sync)
        self.csens.start(self.sync)
        self.dev = dev
        self.depth = np.full((H, W), 1000, np.uint16)
        self.depth[:, W // 2 :] = 2000
        self.color = np.zeros((H, W, 3), np.uint8)
        self.color[:, : W // 2] = (255, 0, 0)
        # The syncer pairs by timestamp and expects the nominal frame gap, so stamps advance
        # by exactly 1000/fps. Host time starts 40 frames back so it never runs ahead of now;
        # the device clock starts at 1e9 ms (the syncer mis-pairs some small bases, 1e3..1e5).
        if self.domain == rs.timestamp_domain.global_time:
            self.base_ms = time.time() * 1000 - 40 * GAP_MS
        else:
            self.base_ms = 1e9
        self.stamps: list[float] = []

    def _push(self) -> None:
        ts = self.base_ms + self.k * GAP_MS
        for sensor, prof, pix, bpp in ((self.dsens, self.dprof, self.depth, 2), (self.csens, self.cprof, self.color, 3)):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride, f.timestamp, f.domain, f.frame_number, f.profile = pix, bpp, W * bpp, ts, self.domain, self.k, prof
            if bpp == 2:
                f.depth_units = 0.001
            sensor.on_video_frame(f)
        self.stamps.append(ts)
        self.k += 1

    def wait(self, timeout_ms: int):
        if self.plugged.is_set():
            for _ in range(4):  # the syncer needs a frame or two to learn both streams
                self._push()
                fs = self.sync.poll_for_frames()
                while fs and fs.size() < 2:
                    fs = self.sync.poll_for_frames()
                if fs:
                    return fs
        return self.sync.wait_for_frames(timeout_ms)  # unplugged: the real SDK timeout error

    def close(self) -> None:
        for s in (self.dsens, self.csens):
            s.stop()
            s.close()


def _camera(domain: str, plugged: threading.Event, opened: list) -> RealSenseCamera:
    return RealSenseCamera(
        timeout_s=2.0, wait_timeout_ms=100, backoff_s=0.01, backoff_max_s=0.05,
        source_factory=lambda: SoftwareSource(plugged, domain, opened),
    )


@needs_sdk
@pytest.mark.parametrize("domain", ["global_time", "hardware_clock"])
def test_software_device_frames_are_aligned_cropped_and_stamped(domain: str) -> None:
    plugged, opened = threading.Event(), []
    plugged.set()
    cam = _camera(domain, plugged, opened)
    cam.start()
    try:
        frames = [cam.capture() for _ in range(5)]
    finally:
        cam.close()
    f = frames[-1]
    assert f.color.shape == (240, 240, 3) and f.depth_mm.shape == (240, 240) and f.depth_mm.dtype == np.uint16
    # Color intrinsics (fx 600, principal point 320,240), cropped 80 px each side, halved.
    assert f.intrinsics.fx == pytest.approx(300.0) and f.intrinsics.cx == pytest.approx((320 - 80 + 0.5) / 2 - 0.5)
    assert tuple(f.color[120, 60]) == (255, 0, 0) and tuple(f.color[120, 180]) == (0, 0, 0)
    # The depth step at source column 320 stays at color column 320 -> output column ~120.
    assert f.depth_mm[120, 100] == 1000 and f.depth_mm[120, 140] == 2000
    assert np.count_nonzero(f.depth_mm) > 0.9 * f.depth_mm.size
    assert cam.stats["timestamp_domain"] == domain
    stamps = [fr.capture_ns for fr in frames]
    assert stamps == sorted(stamps) and len(set(stamps)) == 5  # never a repeated frame
    now = time.time_ns()
    assert all(now - 10_000 * MS < s <= now for s in stamps)
    if domain == "global_time":  # used as is: exactly the SDK's stamp
        assert stamps[-1] in {int(round(t * MS)) for t in opened[0].stamps}


@needs_sdk
def test_unplug_then_replug_reconnects() -> None:
    plugged, opened = threading.Event(), []
    plugged.set()
    cam = _camera("global_time", plugged, opened)
    cam.start()
    try:
        cam.capture()
        plugged.clear()
        assert cam.wait_for(lambda s: s["disconnects"] == 1 and s["open_failures"] >= 1, 5.0)
        try:
            cam.capture()  # a frame taken before the cable came out may still be unread
        except DeviceUnavailable:
            pass
        with pytest.raises(DeviceUnavailable):  # at once, not after a frame timeout
            cam.capture()
        plugged.set()
        assert cam.wait_for(lambda s: s["reconnects"] == 1 and s["connected"], 5.0)
        frame = cam.capture()
        assert frame.depth_mm[120, 100] == 1000
        assert len(opened) >= 3  # first open, at least one failed attempt, the reopen
    finally:
        cam.close()
    assert not cam.stats["connected"]
