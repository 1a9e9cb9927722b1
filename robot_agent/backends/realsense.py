"""The ``"realsense"`` camera: an Intel RealSense D415 (or any D400) through pyrealsense2.

A background thread reads framesets, aligns depth to color (``rs.align``), converts
depth to millimetres, centre-crops and resizes both to 240x240 with matching intrinsics,
maps the frame timestamp to wall time (:mod:`robot_agent.backends.clock`) and leaves the
newest frame in a one-slot mailbox. ``capture`` waits for a frame newer than the last
one it returned, so a stalled camera shows up as :class:`CameraTimeout`, never as a
repeated stale frame. When the device fails or is unplugged the thread closes it, backs
off exponentially and reopens it; meanwhile ``capture`` raises :class:`DeviceUnavailable`.

Where frames come from is injectable: ``source_factory`` returns an object with
``open()``, ``wait(timeout_ms) -> rs.composite_frame`` and ``close()``. The default
opens an ``rs.pipeline``; the tests pass a ``software_device`` that sends synthetic
frames through the real SDK.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable, Protocol

import numpy as np

from robot_agent.backends.clock import ClockMapper
from robot_agent.backends.errors import CameraTimeout, DeviceUnavailable
from robot_agent.backends.imaging import OUT_SIZE, crop_resize_color, crop_resize_depth, crop_resize_intrinsics, depth_to_mm
from robot_agent.hardware.base import Camera, CameraFrame, register_camera
from robot_agent.protocol import Intrinsics

log = logging.getLogger(__name__)


def _rs() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise ImportError("the realsense camera needs pyrealsense2: pip install 'steerlab[realsense]'") from exc
    return rs


class FrameSource(Protocol):
    """Something that yields librealsense framesets holding a color and a depth frame."""

    def open(self) -> None: ...

    def wait(self, timeout_ms: int) -> Any: ...

    def close(self) -> None: ...


class PipelineSource:
    """A real camera: an ``rs.pipeline`` streaming color (rgb8) and depth (z16)."""

    def __init__(self, serial: str | None, width: int, height: int, fps: int) -> None:
        self.serial, self.width, self.height, self.fps = serial, width, height, fps
        self._pipe: Any = None

    def open(self) -> None:
        rs = _rs()
        cfg = rs.config()
        if self.serial:
            cfg.enable_device(self.serial)
        cfg.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        cfg.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        pipe = rs.pipeline()
        pipe.start(cfg)  # raises RuntimeError("No device connected") while unplugged
        self._pipe = pipe

    def wait(self, timeout_ms: int) -> Any:
        return self._pipe.wait_for_frames(timeout_ms)

    def close(self) -> None:
        pipe, self._pipe = self._pipe, None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError:
                pass  # already gone with the device


def color_intrinsics(frame: Any, depth_scale: float = 0.001) -> Intrinsics:
    """Pinhole intrinsics of a librealsense video frame (distortion is ignored: D415 color has none)."""
    i = frame.get_profile().as_video_stream_profile().get_intrinsics()
    return Intrinsics(i.width, i.height, i.fx, i.fy, i.ppx, i.ppy, depth_scale)


@register_camera("realsense")
class RealSenseCamera(Camera):
    """RealSense RGB-D camera at 240x240 with depth aligned to color."""

    def __init__(
        self,
        serial: str | None = None,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        timeout_s: float = 0.1,
        wait_timeout_ms: int = 1000,
        backoff_s: float = 0.5,
        backoff_max_s: float = 8.0,
        source_factory: Callable[[], FrameSource] | None = None,
    ) -> None:
        self.timeout_s = timeout_s
        self.wait_timeout_ms = wait_timeout_ms
        self.backoff_s, self.backoff_max_s = backoff_s, backoff_max_s
        if source_factory is None:
            _rs()  # fail now, with the install hint, rather than in the thread
            source_factory = lambda: PipelineSource(serial, width, height, fps)  # noqa: E731
        self._factory = source_factory
        self._intr = crop_resize_intrinsics(Intrinsics(width, height, 615.0, 615.0, (width - 1) / 2, (height - 1) / 2))[0]
        self._cond = threading.Condition()
        self._frame: CameraFrame | None = None
        self._seq = 0
        self._returned = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.clock = ClockMapper()
        self.stats: dict[str, Any] = {
            "connected": False, "frames": 0, "incomplete": 0, "disconnects": 0, "reconnects": 0,
            "open_failures": 0, "last_error": None, "timestamp_domain": None,
        }

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intr

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="realsense", daemon=True)
            self._thread.start()

    # --- background thread

    def _run(self) -> None:
        rs = _rs()
        backoff = self.backoff_s
        opened_before = False
        while not self._stop.is_set():
            source = self._factory()
            try:
                source.open()
            except RuntimeError as exc:
                self._note(open_failures=1, last_error=f"open: {exc}")
                self._stop.wait(backoff)
                backoff = min(backoff * 2, self.backoff_max_s)
                continue
            backoff = self.backoff_s
            self._note(connected=True, reconnects=int(opened_before))
            opened_before = True
            align = rs.align(rs.stream.color)
            try:
                while not self._stop.is_set():
                    self._process(source.wait(self.wait_timeout_ms), align)
            except RuntimeError as exc:  # "Frame didn't arrive within ...", device lost
                if not self._stop.is_set():
                    log.warning("realsense lost: %s; reopening", exc)
                    self._note(connected=False, disconnects=1, last_error=str(exc))
            finally:
                source.close()
        self._note(connected=False)

    def _process(self, frames: Any, align: Any) -> None:
        arrival = time.time_ns()
        aligned = align.process(frames)
        color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
        if not color or not depth:
            self._note(incomplete=1)
            return
        domain = color.get_frame_timestamp_domain().name
        capture_ns = self.clock.to_wall_ns(color.get_timestamp(), domain, arrival)
        src_intr = color_intrinsics(color)
        intr, box = crop_resize_intrinsics(src_intr, OUT_SIZE, OUT_SIZE)
        rgb = np.asanyarray(color.get_data())
        mm = depth_to_mm(np.asanyarray(depth.get_data()), depth.get_units())
        frame = CameraFrame(crop_resize_color(rgb, box), crop_resize_depth(mm, box), capture_ns, intr)
        with self._cond:
            self._intr = intr
            self._frame = frame
            self._seq += 1
            self.stats["frames"] += 1
            self.stats["timestamp_domain"] = domain
            self._cond.notify_all()

    def _note(self, **changes: Any) -> None:
        """Add to counters (ints) or set fields (others), and wake waiters."""
        with self._cond:
            for k, v in changes.items():
                if isinstance(v, int) and not isinstance(v, bool):
                    self.stats[k] += v
                else:
                    self.stats[k] = v
            self._cond.notify_all()

    # --- Camera API

    def capture(self) -> CameraFrame:
        if self._thread is None:
            self.start()
        with self._cond:

            def fresh() -> bool:
                return self._seq > self._returned

            if not fresh() and not self.stats["connected"] and self.stats["frames"]:
                raise DeviceUnavailable(f"realsense disconnected: {self.stats['last_error']}")
            if not self._cond.wait_for(fresh, self.timeout_s):
                if not self.stats["connected"]:
                    raise DeviceUnavailable(f"realsense not connected: {self.stats['last_error']}")
                raise CameraTimeout(f"no new realsense frame within {self.timeout_s} s")
            self._returned = self._seq
            assert self._frame is not None
            return self._frame

    def wait_for(self, predicate: Callable[[dict[str, Any]], bool], timeout: float) -> bool:
        """Block until ``predicate(stats)`` holds (for tests and tools); False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.stats), timeout)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=max(2.0, self.wait_timeout_ms / 1000 + 1))
            self._thread = None
