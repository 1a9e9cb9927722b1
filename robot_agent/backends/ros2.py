"""ROS 2 robots through zenoh-bridge-ros2dds: a ``"ros2"`` drive and a ``"ros2"`` camera.

The bridge maps a ROS 2 topic ``/a/b`` to the Zenoh key ``a/b`` and forwards the CDR
bytes unchanged, so this module speaks CDR (see :mod:`robot_agent.backends.cdr`) on plain
Zenoh keys and needs no ROS installation on the agent's machine. A TurtleBot listens on
``/cmd_vel``: Humble's turtlebot3 wants ``geometry_msgs/msg/Twist``, Jazzy's wants
``TwistStamped`` (``stamped=True``).
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

import numpy as np

from robot_agent.backends import cdr
from robot_agent.backends.errors import CameraTimeout
from robot_agent.backends.imaging import OUT_SIZE, crop_resize_color, crop_resize_depth, crop_resize_intrinsics, depth_to_mm
from robot_agent.hardware.base import Camera, CameraFrame, Drive, DriveStatus, register_camera, register_drive
from robot_agent.protocol import Intrinsics


def ros_key(topic: str, namespace: str = "") -> str:
    """The Zenoh key the bridge uses for ROS topic ``topic`` under ``namespace``."""
    parts = [p for p in (namespace.strip("/"), topic.strip("/")) if p]
    if not parts:
        raise ValueError("empty topic")
    return "/".join(parts)


class _SessionHolder:
    """Use a Zenoh session given by the caller, or open (and later close) our own."""

    def __init__(self, session: Any = None, connect: str | list[str] | None = None, config_file: str | None = None) -> None:
        self._given = session
        self._connect = [connect] if isinstance(connect, str) else list(connect or [])
        self._config_file = config_file
        self.session: Any = session

    def open(self) -> Any:
        if self.session is None:
            from pathlib import Path

            from robot_agent.zenoh_config import ZenohSettings

            settings = ZenohSettings(connect=self._connect, config_file=Path(self._config_file) if self._config_file else None)
            self.session = settings.open()
        return self.session

    def close(self) -> None:
        if self.session is not None and self._given is None:
            self.session.close()
        self.session = self._given


@register_drive("ros2")
class Ros2Drive(Drive):
    """Publishes each applied (linear, angular) as a Twist/TwistStamped on ``<namespace>/<topic>``."""

    def __init__(
        self,
        topic: str = "cmd_vel",
        namespace: str = "",
        stamped: bool = False,
        frame_id: str = "base_link",
        session: Any = None,
        connect: str | list[str] | None = None,
        zenoh_config: str | None = None,
    ) -> None:
        self.key = ros_key(topic, namespace)
        self.stamped = stamped
        self.frame_id = frame_id
        self._holder = _SessionHolder(session, connect, zenoh_config)
        self._pub: Any = None
        self._published = 0
        self._last = (0.0, 0.0)

    def start(self) -> None:
        import zenoh

        session = self._holder.open()
        self._pub = session.declare_publisher(
            self.key,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.DROP,
            express=True,
        )

    def encode(self, linear: float, angular: float) -> bytes:
        """The CDR payload for one command (also used by tests and tools)."""
        header = cdr.Header.from_ns(time.time_ns(), self.frame_id) if self.stamped else None
        return cdr.encode_twist((linear, 0.0, 0.0), (0.0, 0.0, angular), header)

    def apply(self, linear: float, angular: float) -> None:
        if self._pub is None:
            self.start()
        self._pub.put(self.encode(linear, angular))
        self._published += 1
        self._last = (linear, angular)

    def status(self) -> DriveStatus:
        return DriveStatus(extra={"key": self.key, "published": self._published, "last": list(self._last)})

    def close(self) -> None:
        if self._pub is not None:
            try:
                self._pub.put(self.encode(0.0, 0.0))
            finally:
                self._pub.undeclare()
                self._pub = None
        self._holder.close()


def image_to_array(msg: cdr.Image) -> np.ndarray:
    """Pixels of a raw Image as RGB uint8 (HxWx3) or depth (HxW, uint16 or float32)."""
    channels, dtype, rgb = {
        "rgb8": (3, np.uint8, True),
        "bgr8": (3, np.uint8, False),
        "rgba8": (4, np.uint8, True),
        "bgra8": (4, np.uint8, False),
        "16uc1": (1, np.uint16, True),
        "mono16": (1, np.uint16, True),
        "32fc1": (1, np.float32, True),
    }.get(msg.encoding.lower(), (0, None, True))
    if dtype is None:
        raise ValueError(f"unsupported image encoding {msg.encoding!r}")
    itemsize = np.dtype(dtype).itemsize
    row = msg.width * channels * itemsize
    if msg.step < row or len(msg.data) < msg.step * msg.height:
        raise ValueError(f"image data too short for {msg.width}x{msg.height} {msg.encoding}")
    rows = np.frombuffer(msg.data, np.uint8, count=msg.step * msg.height).reshape(msg.height, msg.step)[:, :row]
    arr = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<"))
    arr = arr.astype(dtype, copy=False).reshape(msg.height, msg.width, channels)
    if channels == 1:
        return arr[:, :, 0]
    arr = arr[:, :, :3]
    return arr if rgb else np.ascontiguousarray(arr[:, :, ::-1])


@register_camera("ros2")
class Ros2Camera(Camera):
    """Subscribes to a ROS 2 RGB-D camera through the bridge and pairs color with depth by stamp.

    The defaults fit realsense2_camera 4.x (``/camera/camera/...``, launched with
    ``align_depth.enable:=true``). Depth must be registered to color.
    ``capture_ns`` is the color header stamp, which is wall time unless the robot runs on
    simulated time.
    """

    def __init__(
        self,
        namespace: str = "camera/camera",
        color_topic: str = "color/image_raw",
        depth_topic: str = "aligned_depth_to_color/image_raw",
        info_topic: str = "color/camera_info",
        compressed: bool = False,
        max_skew_ms: float = 20.0,
        timeout_s: float = 0.5,
        default_hfov_deg: float = 69.4,
        session: Any = None,
        connect: str | list[str] | None = None,
        zenoh_config: str | None = None,
    ) -> None:
        self.keys = {
            "color": ros_key(color_topic + ("/compressed" if compressed and not color_topic.endswith("compressed") else ""), namespace),
            "depth": ros_key(depth_topic, namespace),
            "info": ros_key(info_topic, namespace),
        }
        self.compressed = compressed
        self.max_skew_ns = int(max_skew_ms * 1e6)
        self.timeout_s = timeout_s
        self.default_hfov_deg = default_hfov_deg
        self._holder = _SessionHolder(session, connect, zenoh_config)
        self._subs: list[Any] = []
        self._cond = threading.Condition()
        self._colors: collections.deque[tuple[int, Any]] = collections.deque(maxlen=8)
        self._depths: collections.deque[tuple[int, cdr.Image]] = collections.deque(maxlen=8)
        self._pair: tuple[int, Any, cdr.Image] | None = None
        self._last_returned = -1
        self._info: cdr.CameraInfo | None = None
        self._intr: Intrinsics | None = None
        self.decode_errors = 0

    # --- Zenoh callbacks: decode the CDR envelope, pair, hand off; never block.

    def _on_color(self, sample: Any) -> None:
        try:
            payload = sample.payload.to_bytes()
            msg = cdr.CompressedImage.decode(payload) if self.compressed else cdr.Image.decode(payload)
        except ValueError:
            self.decode_errors += 1
            return
        with self._cond:
            self._colors.append((msg.header.stamp_ns, msg))
            self._match()

    def _on_depth(self, sample: Any) -> None:
        try:
            msg = cdr.Image.decode(sample.payload.to_bytes())
        except ValueError:
            self.decode_errors += 1
            return
        with self._cond:
            self._depths.append((msg.header.stamp_ns, msg))
            self._match()

    def _on_info(self, sample: Any) -> None:
        try:
            info = cdr.CameraInfo.decode(sample.payload.to_bytes())
        except ValueError:
            self.decode_errors += 1
            return
        with self._cond:
            self._info = info

    def _match(self) -> None:
        """Publish the newest color that has a depth within ``max_skew``; drop older ones."""
        for ci in range(len(self._colors) - 1, -1, -1):
            cstamp, cmsg = self._colors[ci]
            best = min(self._depths, key=lambda d: abs(d[0] - cstamp), default=None)
            if best is not None and abs(best[0] - cstamp) <= self.max_skew_ns:
                self._pair = (cstamp, cmsg, best[1])
                for _ in range(ci + 1):
                    self._colors.popleft()
                while self._depths and self._depths[0][0] <= best[0]:
                    self._depths.popleft()
                self._cond.notify_all()
                return

    # --- Camera API

    def start(self) -> None:
        session = self._holder.open()
        for name, cb in (("color", self._on_color), ("depth", self._on_depth), ("info", self._on_info)):
            self._subs.append(session.declare_subscriber(self.keys[name], cb))

    def _source_intrinsics(self, width: int, height: int) -> Intrinsics:
        info = self._info
        if info is not None and info.width == width and info.height == height and info.k[0] > 0:
            k = info.k
            return Intrinsics(width, height, float(k[0]), float(k[4]), float(k[2]), float(k[5]))
        f = (width / 2) / np.tan(np.radians(self.default_hfov_deg) / 2)
        return Intrinsics(width, height, float(f), float(f), (width - 1) / 2, (height - 1) / 2)

    @property
    def intrinsics(self) -> Intrinsics:
        if self._intr is None:
            return crop_resize_intrinsics(self._source_intrinsics(640, 480))[0]
        return self._intr

    def capture(self) -> CameraFrame:
        if not self._subs:
            self.start()
        with self._cond:
            ok = self._cond.wait_for(lambda: self._pair is not None and self._pair[0] > self._last_returned, self.timeout_s)
            if not ok:
                raise CameraTimeout(f"no new color+depth pair on {self.keys['color']} within {self.timeout_s} s")
            stamp, cmsg, dmsg = self._pair  # type: ignore[misc]
            self._last_returned = stamp
        if self.compressed:
            import cv2

            bgr = cv2.imdecode(np.frombuffer(cmsg.data, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"cannot decode compressed color ({cmsg.format!r})")
            color = np.ascontiguousarray(bgr[:, :, ::-1])
        else:
            color = image_to_array(cmsg)
        depth = image_to_array(dmsg)
        depth_mm = depth_to_mm(depth, 1.0 if depth.dtype == np.float32 else 0.001)
        h, w = color.shape[:2]
        if depth_mm.shape != (h, w):
            import cv2

            depth_mm = cv2.resize(depth_mm, (w, h), interpolation=cv2.INTER_NEAREST)
        intr, box = crop_resize_intrinsics(self._source_intrinsics(w, h), OUT_SIZE, OUT_SIZE)
        self._intr = intr
        return CameraFrame(crop_resize_color(color, box), crop_resize_depth(depth_mm, box), stamp, intr)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
        self._holder.close()
