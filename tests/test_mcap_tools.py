"""What `mcap doctor` and Foxglove check in a recording: log-time order, calibration topics,
transforms and the header's library string. (The `mcap` CLI is a Go binary that no package
registry here ships, so the order check reads the file with the mcap library.)"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from robot_agent import software_version
from server.catalog.db import Catalog
from server.synthetic.session import record_session
from server.recording import ros2msgs as m
from server.settings import DataDir


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    paths = DataDir(tmp_path_factory.mktemp("tools") / "data").ensure()
    cat = Catalog(paths.catalog)
    sid = record_session(paths, cat, 45, drop=[20])
    return paths.recordings / f"{sid}.mcap"


def test_messages_are_in_log_time_order_from_the_start_event_on(recording: Path) -> None:
    from mcap.records import Channel, Header, Message
    from mcap.stream_reader import StreamReader

    topics: dict[int, str] = {}
    stream: list[tuple[str, int]] = []  # in file order
    with open(recording, "rb") as f:
        for rec in StreamReader(f).records:
            if isinstance(rec, Header):
                header = rec
            elif isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                stream.append((topics[rec.channel_id], rec.log_time))
    times = [t for _topic, t in stream]
    assert times == sorted(times), "file order is not log-time order (mcap doctor --strict-message-order)"
    first_frame = next(t for topic, t in stream if topic == m.TOPIC_COLOR)
    # the first event is the start event, at the first frame's capture time
    assert next(ns for topic, ns in stream if topic == m.TOPIC_EVENTS) == first_frame
    assert header.profile == "ros2" and header.library.startswith(f"steerlab {software_version()}; mcap")


def test_every_image_topic_has_camera_info_under_its_prefix(recording: Path) -> None:
    from mcap.reader import make_reader

    with open(recording, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    schema = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    images = [t for t, s in schema.items() if s in ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")]
    assert sorted(images) == sorted([m.TOPIC_COLOR, m.TOPIC_DEPTH])
    assert m.TOPIC_DEPTH == "/camera/aligned_depth_to_color/image_raw"
    for topic in images:  # Foxglove's Image panel looks for <image topic's namespace>/camera_info
        ns = topic.removesuffix("/compressed").rsplit("/", 1)[0]
        assert schema.get(f"{ns}/camera_info") == "sensor_msgs/msg/CameraInfo", topic
    counts = summary.statistics.channel_message_counts
    by_topic = {c.topic: counts[c.id] for c in summary.channels.values()}
    assert by_topic[m.TOPIC_DEPTH_INFO] == by_topic[m.TOPIC_INFO] == by_topic[m.TOPIC_DEPTH] == 44


def test_tf_static_links_base_link_to_the_optical_frame_in_rosbags(recording: Path) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([recording], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = [c for c in reader.connections if c.topic == m.TOPIC_TF_STATIC]
        assert [c.msgtype for c in conns] == ["tf2_msgs/msg/TFMessage"]
        msgs = [reader.deserialize(raw, c.msgtype) for c, _t, raw in reader.messages(connections=conns)]
        image = next(c for c in reader.connections if c.topic == m.TOPIC_COLOR)
        frame_id = reader.deserialize(next(reader.messages(connections=[image]))[2], image.msgtype).header.frame_id
    assert len(msgs) == 1 and len(msgs[0].transforms) == 1
    tf = msgs[0].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == (m.BASE_FRAME, frame_id) == ("base_link", m.CAMERA_FRAME)
    q = tf.transform.rotation
    x, y, z, w = q.x, q.y, q.z, q.w
    rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip
    # optical z (forward) is base x, optical x (right) is base -y, optical y (down) is base -z
    assert np.allclose(rot @ [0, 0, 1], [1, 0, 0]) and np.allclose(rot @ [1, 0, 0], [0, -1, 0])
    assert np.allclose(rot @ [0, 1, 0], [0, 0, -1]) and tf.transform.translation.z > 0
