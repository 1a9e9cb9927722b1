"""ROS 2 message definitions and builders for the steerlab MCAP layout.

The definitions are the ROS 2 (Humble and later) ``.msg`` files, field for field, in the
"concatenated dependencies" form that rosbag2 writes into MCAP schemas and that
``mcap_ros2`` parses: the top-level type first, then each dependency after a line of 80 ``=``
and a ``MSG: pkg/Type`` line. Builders return plain dicts, which ``mcap_ros2``'s encoder
accepts; keeping them here means the topic layout is defined in one place.
"""

from __future__ import annotations

import json
import math
import struct
from typing import Any

from robot_agent.protocol import Command, Frameset, Intrinsics, State

SEP = "=" * 80

_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_ROI = "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
_VECTOR3 = "float64 x\nfloat64 y\nfloat64 z\n"
_TWIST = "Vector3 linear\nVector3 angular\n"


def _concat(main: str, *deps: tuple[str, str]) -> str:
    parts = [main]
    for name, text in deps:
        parts.append(f"{SEP}\nMSG: {name}\n{text}")
    return "".join(p if p.endswith("\n") else p + "\n" for p in parts)


_HEADER_DEPS = (("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME))

# ROS 2 type name -> concatenated message definition.
MSGDEFS: dict[str, str] = {
    "sensor_msgs/msg/CompressedImage": _concat("std_msgs/Header header\nstring format\nuint8[] data\n", *_HEADER_DEPS),
    "sensor_msgs/msg/Image": _concat(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\n"
        "uint8[] data\n",
        *_HEADER_DEPS,
    ),
    "sensor_msgs/msg/CameraInfo": _concat(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\n"
        "float64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n",
        *_HEADER_DEPS,
        ("sensor_msgs/RegionOfInterest", _ROI),
    ),
    "geometry_msgs/msg/TwistStamped": _concat(
        "std_msgs/Header header\nTwist twist\n",
        *_HEADER_DEPS,
        ("geometry_msgs/Twist", _TWIST),
        ("geometry_msgs/Vector3", _VECTOR3),
    ),
    "std_msgs/msg/String": "string data\n",
    "tf2_msgs/msg/TFMessage": _concat(
        "geometry_msgs/TransformStamped[] transforms\n",
        ("geometry_msgs/TransformStamped", "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"),
        *_HEADER_DEPS,
        ("geometry_msgs/Transform", "Vector3 translation\nQuaternion rotation\n"),
        ("geometry_msgs/Vector3", _VECTOR3),
        ("geometry_msgs/Quaternion", "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"),
    ),
    "steerlab_msgs/msg/FrameInfo": (
        "uint64 frame_seq\nint64 capture_ns\nuint64 cmd_seq\nfloat64 linear\nfloat64 angular\nstring mode\n"
        "float64 expert_angular\n"
    ),
}

# Topic -> ROS 2 type: the MCAP layout of docs/recording.md.
TOPIC_COLOR = "/camera/color/image_raw/compressed"
# Depth is aligned to colour: RealSense's ROS names for that stream (align_depth enabled).
TOPIC_DEPTH = "/camera/aligned_depth_to_color/image_raw"
TOPIC_DEPTH_LEGACY = "/camera/depth/image_rect_raw"  # recordings made before the rename
TOPIC_INFO = "/camera/color/camera_info"
TOPIC_DEPTH_INFO = "/camera/aligned_depth_to_color/camera_info"
TOPIC_TF_STATIC = "/tf_static"
TOPIC_FRAME = "/steerlab/frame"
TOPIC_APPLIED = "/cmd_vel/applied"
TOPIC_SENT = "/cmd_vel/sent"
TOPIC_STATE = "/steerlab/state"
TOPIC_EVENTS = "/steerlab/events"

TOPICS: dict[str, str] = {
    TOPIC_COLOR: "sensor_msgs/msg/CompressedImage",
    TOPIC_DEPTH: "sensor_msgs/msg/Image",
    TOPIC_INFO: "sensor_msgs/msg/CameraInfo",
    TOPIC_DEPTH_INFO: "sensor_msgs/msg/CameraInfo",
    TOPIC_TF_STATIC: "tf2_msgs/msg/TFMessage",
    TOPIC_FRAME: "steerlab_msgs/msg/FrameInfo",
    TOPIC_APPLIED: "geometry_msgs/msg/TwistStamped",
    TOPIC_SENT: "geometry_msgs/msg/TwistStamped",
    TOPIC_STATE: "std_msgs/msg/String",
    TOPIC_EVENTS: "std_msgs/msg/String",
}

# Depth is registered to the color camera (see Intrinsics), so both share its optical frame.
CAMERA_FRAME = "camera_color_optical_frame"
BASE_FRAME = "base_link"
METADATA_SESSION = "steerlab.session"
METADATA_CAMERA = "steerlab.camera"
METADATA_SUMMARY = "steerlab.summary"
METADATA_RECOVERY = "steerlab.recovery"


def stamp(ns: int) -> dict[str, int]:
    """A builtin_interfaces/Time from integer nanoseconds (floor division also for negatives)."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def header(ns: int, frame_id: str) -> dict[str, Any]:
    return {"stamp": stamp(ns), "frame_id": frame_id}


def compressed_image(fs: Frameset) -> dict[str, Any]:
    """Color exactly as received: the agent's JPEG bytes, not re-encoded."""
    return {"header": header(fs.capture_ns, CAMERA_FRAME), "format": "jpeg", "data": fs.color_jpeg}


def depth_image(ns: int, raw_le_u16: bytes, width: int, height: int) -> dict[str, Any]:
    """16UC1 millimetres, little-endian rows of ``2 * width`` bytes."""
    return {
        "header": header(ns, CAMERA_FRAME),
        "height": height,
        "width": width,
        "encoding": "16UC1",
        "is_bigendian": 0,
        "step": 2 * width,
        "data": raw_le_u16,
    }


def camera_info(ns: int, k: Intrinsics) -> dict[str, Any]:
    """Pinhole CameraInfo: no distortion (plumb_bob with zero D), identity R, P = [K | 0]."""
    return {
        "header": header(ns, CAMERA_FRAME),
        "height": k.height,
        "width": k.width,
        "distortion_model": "plumb_bob",
        "d": [0.0] * 5,
        "k": [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
        "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "p": [k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def tf_static(ns: int) -> dict[str, Any]:
    """``base_link`` -> ``camera_color_optical_frame``: the camera mount, in ROS's optical axes.

    The translation is the sim robot's camera mount; the rotation turns ``base_link``'s
    x-forward, z-up axes into the optical frame's z-forward, y-down ones.
    """
    from robot_agent.sim.robot import CAMERA_POS

    x, y, z = (float(v) for v in CAMERA_POS)
    return {"transforms": [{
        "header": header(ns, BASE_FRAME), "child_frame_id": CAMERA_FRAME,
        "transform": {"translation": {"x": x, "y": y, "z": z},
                      "rotation": {"x": -0.5, "y": 0.5, "z": -0.5, "w": 0.5}},
    }]}  # fmt: skip


def frame_info(fs: Frameset) -> dict[str, Any]:
    a = fs.applied
    return {
        "frame_seq": fs.seq,
        "capture_ns": fs.capture_ns,
        "cmd_seq": a.seq,
        "linear": a.linear,
        "angular": a.angular,
        "mode": a.mode.name.lower(),
        # What the sim expert would command for this capture; NaN when there is no expert.
        "expert_angular": math.nan if fs.expert_angular is None else float(fs.expert_angular),
    }


def twist_stamped(ns: int, linear: float, angular: float) -> dict[str, Any]:
    return {
        "header": header(ns, BASE_FRAME),
        "twist": {"linear": {"x": float(linear), "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": float(angular)}},
    }


def applied_twist(fs: Frameset) -> dict[str, Any]:
    return twist_stamped(fs.capture_ns, fs.applied.linear, fs.applied.angular)


def sent_twist(cmd: Command) -> dict[str, Any]:
    return twist_stamped(cmd.stamp_ns, cmd.linear, cmd.angular)


def frame_messages(fs: Frameset, depth_raw: bytes | None) -> list[tuple[str, dict[str, Any]]]:
    """(topic, message) of every per-capture topic of one frameset, in the recorded order.

    ``depth_raw`` is the depth image as little-endian 16-bit rows (``None`` leaves the depth
    image out). The recorder and the Foxglove live stream both use this, so the live topics
    and messages are the recorded ones.
    """
    k, ns = fs.intrinsics, fs.capture_ns
    info = camera_info(ns, k)
    out = [(TOPIC_COLOR, compressed_image(fs))]
    if depth_raw is not None:
        out.append((TOPIC_DEPTH, depth_image(ns, depth_raw, k.width, k.height)))
    out += [(TOPIC_INFO, info), (TOPIC_DEPTH_INFO, info), (TOPIC_FRAME, frame_info(fs)),
            (TOPIC_APPLIED, applied_twist(fs))]
    return out


def state_string(st: State) -> dict[str, str]:
    """The ``/steerlab/state`` message: the agent's State as JSON."""
    from dataclasses import asdict

    return json_string(asdict(st))


def json_string(obj: Any) -> dict[str, str]:
    """A std_msgs/String holding compact JSON."""
    return {"data": json.dumps(obj, separators=(",", ":"), default=str)}


def encode_string_cdr(text: str) -> bytes:
    """CDR (little-endian, with the 4-byte encapsulation header) of a std_msgs/String.

    Used where the raw MCAP writer is used instead of mcap_ros2's (file recovery).
    """
    raw = text.encode("utf-8") + b"\x00"
    return b"\x00\x01\x00\x00" + struct.pack("<I", len(raw)) + raw
