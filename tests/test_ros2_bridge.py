"""ROS 2 interop: our CDR codec against rosbags, and the ros2 drive/camera over real Zenoh."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from robot_agent.backends import cdr
from robot_agent.backends.errors import CameraTimeout
from robot_agent.backends.ros2 import Ros2Camera, Ros2Drive, image_to_array, ros_key
from robot_agent.zenoh_config import connector, free_tcp_endpoint, listener

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types


def _header(sec: int = 17, nsec: int = 123_456_789, frame: str = "camera_color_optical_frame"):
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame)


@pytest.mark.parametrize("stamped", [False, True])
def test_twist_matches_rosbags(stamped: bool) -> None:
    header = cdr.Header(17, 5, "base_link") if stamped else None
    ours = cdr.encode_twist((0.1, 0.0, 0.0), (0.0, 0.0, -0.3), header)
    V = T["geometry_msgs/msg/Vector3"]
    twist = T["geometry_msgs/msg/Twist"](linear=V(x=0.1, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=-0.3))
    if stamped:
        msg = T["geometry_msgs/msg/TwistStamped"](header=_header(17, 5, "base_link"), twist=twist)
        name = "geometry_msgs/msg/TwistStamped"
    else:
        msg, name = twist, "geometry_msgs/msg/Twist"
    assert ours == bytes(TS.serialize_cdr(msg, name))
    back = TS.deserialize_cdr(ours, name)
    assert (back.twist if stamped else back).angular.z == -0.3
    h, lin, ang = cdr.decode_twist(ours, stamped)
    assert lin == (0.1, 0.0, 0.0) and ang == (0.0, 0.0, -0.3)
    assert (h is not None) == stamped


def test_image_both_directions() -> None:
    # Odd-length strings force the alignment padding paths.
    data = np.arange(3 * 5 * 2, dtype=np.uint8)
    ours = cdr.Image(cdr.Header(1, 2, "abc"), 3, 5, "16UC1", 0, 10, data.tobytes()).encode()
    ref = T["sensor_msgs/msg/Image"](header=_header(1, 2, "abc"), height=3, width=5, encoding="16UC1", is_bigendian=0, step=10, data=data)
    assert ours == bytes(TS.serialize_cdr(ref, "sensor_msgs/msg/Image"))
    # Decode what rosbags wrote.
    ref2 = T["sensor_msgs/msg/Image"](header=_header(), height=2, width=2, encoding="rgb8", is_bigendian=0, step=6, data=np.arange(12, dtype=np.uint8))
    got = cdr.Image.decode(bytes(TS.serialize_cdr(ref2, "sensor_msgs/msg/Image")))
    assert (got.header.sec, got.header.nanosec, got.header.frame_id) == (17, 123_456_789, "camera_color_optical_frame")
    assert got.encoding == "rgb8" and got.step == 6
    assert image_to_array(got).tolist() == np.arange(12).reshape(2, 2, 3).tolist()


def test_compressed_and_camera_info_both_directions() -> None:
    ours = cdr.CompressedImage(cdr.Header(3, 4, "f"), "jpeg", b"\xff\xd8xyz").encode()
    ref = T["sensor_msgs/msg/CompressedImage"](header=_header(3, 4, "f"), format="jpeg", data=np.frombuffer(b"\xff\xd8xyz", np.uint8))
    assert ours == bytes(TS.serialize_cdr(ref, "sensor_msgs/msg/CompressedImage"))

    k = np.array([615.0, 0, 320.5, 0, 616.0, 240.25, 0, 0, 1])
    p = np.array([615.0, 0, 320.5, 0, 0, 616.0, 240.25, 0, 0, 0, 1, 0])
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=1, y_offset=2, height=3, width=4, do_rectify=True)
    ref_info = T["sensor_msgs/msg/CameraInfo"](
        header=_header(), height=480, width=640, distortion_model="plumb_bob", d=np.array([0.1, 0.0, 0.0, 0.0, 0.0]),
        k=k, r=np.eye(3).ravel(), p=p, binning_x=0, binning_y=0, roi=roi,
    )
    theirs = bytes(TS.serialize_cdr(ref_info, "sensor_msgs/msg/CameraInfo"))
    info = cdr.CameraInfo.decode(theirs)
    assert info.k.tolist() == k.tolist() and info.d.tolist() == [0.1, 0, 0, 0, 0] and info.roi == (1, 2, 3, 4, True)
    assert info.encode() == theirs
    back = TS.deserialize_cdr(info.encode(), "sensor_msgs/msg/CameraInfo")
    assert back.p.tolist() == p.tolist() and back.distortion_model == "plumb_bob"


def test_malformed_cdr_raises_cdr_error() -> None:
    good = cdr.Image(cdr.Header(1, 2, "abc"), 1, 1, "mono16", 0, 2, b"\x01\x02").encode()
    for bad in (b"", b"\x01\x00\x00\x00" + good[4:], good[:-1], good[:20]):
        with pytest.raises(cdr.CdrError):
            cdr.Image.decode(bad)


def test_ros_key() -> None:
    assert ros_key("cmd_vel") == "cmd_vel"
    assert ros_key("/cmd_vel", "/robot1") == "robot1/cmd_vel"


@pytest.fixture
def peers():
    ep = free_tcp_endpoint()
    a = listener(ep).open()
    b = connector(ep).open()
    yield a, b
    b.close()
    a.close()


def test_drive_publishes_twist_stamped_to_bridge_key(peers) -> None:
    bridge, agent = peers
    got: list[bytes] = []
    ev = threading.Event()

    def on_cmd(sample) -> None:
        got.append(sample.payload.to_bytes())
        if len(got) >= 2:
            ev.set()

    sub = bridge.declare_subscriber("robot1/cmd_vel", on_cmd)
    drive = Ros2Drive(namespace="robot1", stamped=True, session=agent)
    drive.start()
    # The subscription may take a moment to reach the publisher: resend until seen.
    for _ in range(200):
        drive.apply(0.1, 0.2)
        if ev.wait(0.02):
            break
    drive.close()  # sends a final zero twist
    assert ev.is_set()
    msg = TS.deserialize_cdr(got[0], "geometry_msgs/msg/TwistStamped")
    assert msg.twist.linear.x == pytest.approx(0.1) and msg.twist.angular.z == pytest.approx(0.2)
    assert msg.header.frame_id == "base_link" and msg.header.stamp.sec > 1_600_000_000
    sub.undeclare()


def _publish_rgbd(session, stamp_ns: int, depth_m: float, compressed: bool) -> None:
    h, w = 480, 640
    header = cdr.Header.from_ns(stamp_ns, "cam")
    color = np.zeros((h, w, 3), np.uint8)
    color[:, : w // 2] = (255, 0, 0)  # left half red in RGB
    if compressed:
        ok, jpg = cv2.imencode(".jpg", color[:, :, ::-1])
        assert ok
        session.put("cam/color/image_raw/compressed", cdr.CompressedImage(header, "jpeg", jpg.tobytes()).encode())
    else:
        bgr = np.ascontiguousarray(color[:, :, ::-1])
        session.put("cam/color/image_raw", cdr.Image(header, h, w, "bgr8", 0, w * 3, bgr.tobytes()).encode())
    depth = np.full((h, w), depth_m, np.float32)
    depth[0, 0] = np.nan
    # Depth stamped 3 ms off color: pairing must tolerate the skew.
    dh = cdr.Header.from_ns(stamp_ns + 3_000_000, "cam")
    session.put("cam/aligned_depth_to_color/image_raw", cdr.Image(dh, h, w, "32FC1", 0, w * 4, depth.tobytes()).encode())


@pytest.mark.parametrize("compressed", [False, True])
def test_camera_pairs_and_resizes(peers, compressed: bool) -> None:
    robot, agent = peers
    cam = Ros2Camera(namespace="cam", compressed=compressed, timeout_s=0.05, session=agent)
    cam.start()
    k = [600.0, 0, 320.0, 0, 600.0, 240.0, 0, 0, 1]
    info = cdr.CameraInfo(cdr.Header(0, 0, "cam"), 480, 640, k=np.array(k), p=np.zeros(12))
    frame = None
    for i in range(200):  # until the subscriptions have propagated
        robot.put("cam/color/camera_info", info.encode())
        last_stamp = 1_700_000_000_000_000_000 + i * 33_000_000
        _publish_rgbd(robot, last_stamp, 1.25, compressed)
        try:
            frame = cam.capture()
        except CameraTimeout:
            continue
        if frame.intrinsics.fx == pytest.approx(300.0):  # CameraInfo has arrived too
            break
    assert frame is not None
    assert frame.color.shape == (240, 240, 3) and frame.depth_mm.shape == (240, 240)
    assert frame.depth_mm.dtype == np.uint16 and int(np.median(frame.depth_mm)) == 1250
    assert frame.color[120, 10, 0] > 200 and frame.color[120, 230, 0] < 50
    assert (frame.capture_ns - 1_700_000_000_000_000_000) % 33_000_000 == 0  # the color stamp
    # 640x480 -> centre 480x480 -> 240x240: f halves, cx follows the crop.
    assert frame.intrinsics.fx == pytest.approx(300.0)
    assert frame.intrinsics.cx == pytest.approx((320.0 - 80 + 0.5) * 0.5 - 0.5)
    # Never a stale repeat: once the last published pair is read, capture times out.
    cam.timeout_s = 2.0
    while frame.capture_ns != last_stamp:
        frame = cam.capture()
    cam.timeout_s = 0.05
    with pytest.raises(CameraTimeout):
        cam.capture()
    cam.close()
