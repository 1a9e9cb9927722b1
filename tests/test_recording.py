"""The recorder end to end: framesets in, a ROS 2 MCAP file and a catalog row out."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from robot_agent.codec import decode_depth
from robot_agent.protocol import Command, Mode, State
from server.catalog import Catalog
from server.catalog import sessions as db
from server.recording import AlreadyRecording, NotRecording, RecordingManager
from server.recording import ros2msgs as m
from server.synthetic.framesets import framesets
from server.settings import DataDir

N = 24
PER_FRAME = (m.TOPIC_COLOR, m.TOPIC_DEPTH, m.TOPIC_INFO, m.TOPIC_DEPTH_INFO, m.TOPIC_FRAME, m.TOPIC_APPLIED)


@pytest.fixture
def paths(data_dir: Path) -> DataDir:
    return DataDir(data_dir).ensure()


@pytest.fixture
def catalog(paths: DataDir) -> Catalog:
    cat = Catalog(paths.catalog)
    yield cat
    cat.close()


def read_all(path: Path) -> tuple[dict[str, list], dict[str, dict], object, dict[str, tuple[str, str, str]]]:
    """Decoded messages per topic, metadata records, header, and per-topic (schema, schema enc, msg enc)."""
    by_topic: dict[str, list] = defaultdict(list)
    kinds = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        for schema, channel, message, ros in reader.iter_decoded_messages():
            by_topic[channel.topic].append((message, ros))
            kinds[channel.topic] = (schema.name, schema.encoding, channel.message_encoding)
        f.seek(0)
        meta = {r.name: dict(r.metadata) for r in make_reader(f).iter_metadata()}
    return by_topic, meta, header, kinds


def test_round_trip_layout_timestamps_and_images(paths: DataDir, catalog: Catalog) -> None:
    sent = framesets(N, seed=1)
    rec = RecordingManager(paths, catalog, sync_interval_s=60)
    sid = rec.start("sim1", {"operator": "ada", "world": "office", "seed": 7})
    for i, fs in enumerate(sent):
        rec.on_frameset("sim1", fs, fs.capture_ns + 1000)
        rec.on_command_sent("sim1", Command(i, fs.capture_ns - 5, 0.1, -0.2, Mode.TELEOP, "server"))
        if i % 5 == 0:
            rec.on_state("sim1", State(robot_id="sim1", stamp_ns=fs.capture_ns + 7, mode="teleop", applied={}))
    rec.on_frameset("other", sent[0], 0)  # another robot, not recording: ignored
    summary = rec.stop("sim1")
    assert rec.status("sim1") is None

    path = paths.root / summary["path"]
    assert path == paths.recordings / f"{sid}.mcap"
    topics, meta, header, kinds = read_all(path)
    assert header.profile == "ros2"
    for topic, ros_type in m.TOPICS.items():
        assert kinds[topic] == (ros_type, "ros2msg", "cdr"), topic
    for topic in PER_FRAME:
        assert len(topics[topic]) == N, topic
    assert len(topics[m.TOPIC_SENT]) == N and len(topics[m.TOPIC_STATE]) == 5

    for i, fs in enumerate(sent):
        msgs = {t: topics[t][i] for t in PER_FRAME}
        for t, (record, ros) in msgs.items():
            assert record.log_time == record.publish_time == fs.capture_ns, t
            if hasattr(ros, "header"):
                assert ros.header.stamp.sec * 10**9 + ros.header.stamp.nanosec == fs.capture_ns
        color, depth = msgs[m.TOPIC_COLOR][1], msgs[m.TOPIC_DEPTH][1]
        assert color.format == "jpeg" and bytes(color.data) == fs.color_jpeg  # never re-encoded
        assert (depth.encoding, depth.width, depth.height, depth.step, depth.is_bigendian) == ("16UC1", 240, 240, 480, 0)
        np.testing.assert_array_equal(
            np.frombuffer(bytes(depth.data), "<u2").reshape(240, 240), decode_depth(fs.depth_png)
        )
        info = msgs[m.TOPIC_INFO][1]
        k = fs.intrinsics
        assert list(info.k) == [k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1] and info.distortion_model == "plumb_bob"
        frame, applied = msgs[m.TOPIC_FRAME][1], msgs[m.TOPIC_APPLIED][1]
        assert (frame.frame_seq, frame.cmd_seq, frame.mode) == (fs.seq, fs.applied.seq, "teleop")
        assert applied.twist.angular.z == fs.applied.angular and applied.twist.linear.x == fs.applied.linear
    sent_msg, sent_ros = topics[m.TOPIC_SENT][0]
    assert sent_msg.log_time == sent[0].capture_ns - 5 and sent_ros.twist.angular.z == -0.2
    assert json.loads(topics[m.TOPIC_STATE][0][1].data)["robot_id"] == "sim1"

    session_meta = meta[m.METADATA_SESSION]
    assert (session_meta["session_id"], session_meta["robot_id"], session_meta["world"]) == (sid, "sim1", "office")
    assert session_meta["seed"] == "7" and session_meta["operator"] == "ada" and "started_at" in session_meta
    assert "software_version" in session_meta and meta[m.METADATA_CAMERA]["fx"] == str(sent[0].intrinsics.fx)
    assert meta[m.METADATA_SUMMARY]["frames"] == str(N)

    row = db.get(catalog, sid)
    assert row is not None and row.status == "complete" and not row.recovered
    assert (row.frames, row.lost_gap, row.lost_overflow, row.world, row.seed, row.operator) == (N, 0, 0, "office", 7, "ada")
    assert row.bytes == path.stat().st_size == summary["bytes"]
    assert row.duration_s == pytest.approx((sent[-1].capture_ns - sent[0].capture_ns) / 1e9)
    assert sum(row.label_histogram.values()) == N and row.label_histogram["-0.3"] == len(range(0, N, 7))
    thumb = paths.root / row.thumbnail
    assert thumb.exists() and thumb.read_bytes()[:2] == b"\xff\xd8"


def test_messages_match_ros2_humble_definitions_and_decode_with_rosbags(paths: DataDir, catalog: Catalog) -> None:
    """Our msg text parses to the same fields as rosbags' ROS 2 Humble store, and CDR agrees."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    for name, text in m.MSGDEFS.items():
        if name.startswith("steerlab_msgs/"):
            continue
        for typename, fields in get_types_from_msg(text, name).items():
            assert fields == store.fielddefs[typename], typename
    rec = RecordingManager(paths, catalog)
    rec.start("sim1", {})
    fs = framesets(1)[0]
    rec.on_frameset("sim1", fs, 0)
    path = paths.root / rec.stop("sim1")["path"]
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=[m.TOPIC_COLOR, m.TOPIC_INFO]):
            ros = store.deserialize_cdr(message.data, schema.name)
            if channel.topic == m.TOPIC_COLOR:
                assert ros.data.tobytes() == fs.color_jpeg
            else:
                assert ros.p[0] == fs.intrinsics.fx and ros.header.frame_id == m.CAMERA_FRAME


def test_sequence_gaps_are_counted_and_recorded_as_events(paths: DataDir, catalog: Catalog) -> None:
    sent = [fs for fs in framesets(20) if fs.seq not in (5, 6, 7, 12)]
    rec = RecordingManager(paths, catalog)
    sid = rec.start("sim1", {})
    for fs in sent:
        rec.on_frameset("sim1", fs, 0)
    rec.on_frameset("sim1", sent[-1], 0)  # a duplicate is neither written twice nor lost
    assert rec.status("sim1")["lost_gap"] == 4
    summary = rec.stop("sim1")
    assert (summary["frames"], summary["lost_gap"], summary["lost_overflow"]) == (16, 4, 0)
    topics, *_ = read_all(paths.root / summary["path"])
    events = [json.loads(ros.data) for _, ros in topics[m.TOPIC_EVENTS]]
    gaps = [e for e in events if e["type"] == "gap"]
    assert gaps == [{"type": "gap", "from_seq": 5, "to_seq": 7, "lost": 3}, {"type": "gap", "from_seq": 12, "to_seq": 12, "lost": 1}]
    assert db.get(catalog, sid).lost_gap == 4


def test_queue_overflow_with_a_held_writer_is_counted(paths: DataDir, catalog: Catalog) -> None:
    import threading

    from server.recording.writer import SessionWriter

    entered, release = threading.Event(), threading.Event()

    class HeldWriter(SessionWriter):
        def write_frameset(self, fs):  # type: ignore[override]
            if fs.seq == 1:
                entered.set()
                assert release.wait(10)
            super().write_frameset(fs)

    rec = RecordingManager(paths, catalog, queue_size=4, writer_factory=HeldWriter)
    rec.start("sim1", {})
    sent = framesets(11)
    rec.on_frameset("sim1", sent[0], 0)
    assert entered.wait(10)  # the writer holds frame 1; the queue is empty again
    for fs in sent[1:]:
        rec.on_frameset("sim1", fs, 0)  # never blocks: 4 fit, 6 overflow
    st = rec.status("sim1")
    assert (st["lost_overflow"], st["queued"], st["lost_gap"]) == (6, 4, 0)
    release.set()
    summary = rec.stop("sim1")
    assert (summary["frames"], summary["lost_overflow"], summary["lost"]) == (5, 6, 6)
    topics, *_ = read_all(paths.root / summary["path"])
    assert [ros.frame_seq for _, ros in topics[m.TOPIC_FRAME]] == [1, 2, 3, 4, 5]
    overflow = [json.loads(r.data) for _, r in topics[m.TOPIC_EVENTS] if json.loads(r.data)["type"] == "overflow"]
    assert overflow == [{"type": "overflow", "from_seq": 6, "to_seq": 11, "lost": 6, "dropped_other": 0}]


def test_chunks_hold_whole_framesets(paths: DataDir, catalog: Catalog) -> None:
    """A crash can only cut off whole frames: every chunk holds all 5 messages of its frames."""
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    rec = RecordingManager(paths, catalog, chunk_bytes=150_000)
    rec.start("sim1", {})
    sent = framesets(30)
    for fs in sent:
        rec.on_frameset("sim1", fs, 0)
    path = paths.root / rec.stop("sim1")["path"]
    where: dict[int, list[int]] = defaultdict(list)  # capture time -> chunk index of each message
    chunks = 0
    with open(path, "rb") as f:
        for record in StreamReader(f, emit_chunks=True).records:
            if isinstance(record, Chunk):
                chunks += 1
                for r in breakup_chunk(record):
                    if isinstance(r, Message):
                        where[r.log_time].append(chunks)
    for fs in sent:
        # the first frame also carries the start event and /tf_static, stamped with its capture time
        assert len(where[fs.capture_ns]) == len(PER_FRAME) + 2 * (fs is sent[0]), fs.seq
        assert len(set(where[fs.capture_ns])) == 1, fs.seq
    assert chunks >= 10


def test_start_stop_errors_and_status(paths: DataDir, catalog: Catalog) -> None:
    rec = RecordingManager(paths, catalog)
    sid = rec.start("sim1", {"world": "empty_room"})
    with pytest.raises(AlreadyRecording):
        rec.start("sim1", {})
    with pytest.raises(NotRecording):
        rec.stop("sim2")
    with pytest.raises(ValueError):
        rec.start("bad/id", {})
    sid2 = rec.start("sim2", {})
    assert sid2 != sid and sorted([sid, sid2]) == sorted(rec.recording().values())
    st = rec.status("sim1")
    assert st["session_id"] == sid and st["frames"] == 0 and Path(st["path"]).exists()
    assert db.get(catalog, sid).status == "recording"
    rec.close()
    assert rec.recording() == {}
    assert {r.status for r in db.list_sessions(catalog)} == {"complete"}


def test_a_failing_writer_fails_loudly_and_its_file_is_recovered(paths: DataDir, catalog: Catalog) -> None:
    from server.recording.writer import SessionWriter

    class DiskFull(SessionWriter):
        def write_frameset(self, fs):  # type: ignore[override]
            if fs.seq == 8:
                raise OSError(28, "No space left on device")
            super().write_frameset(fs)

    rec = RecordingManager(paths, catalog, chunk_bytes=300_000, writer_factory=DiskFull)  # 3 frames a chunk
    sid = rec.start("sim1", {})
    sent = framesets(12, distinct=4)
    for fs in sent[:8]:
        rec.on_frameset("sim1", fs, 0)
    # Wait for the writer to hit frame 8 (its thread ends), then keep sending: counted, not dropped.
    session = rec._active["sim1"]
    session.thread.join(10)
    assert "No space left" in rec.status("sim1")["error"]
    for fs in sent[8:]:
        rec.on_frameset("sim1", fs, 0)
    summary = rec.stop("sim1")
    # Frames 1-6 were in closed chunks; 7 was in the open chunk; 8 failed; 9-12 came after.
    assert (summary["status"], summary["frames"], summary["lost_crash"], summary["lost_overflow"]) == ("recovered", 6, 1, 5)
    assert "No space left" in summary["error"] and summary["lost"] == 6
    assert (paths.recordings / f"{sid}.mcap.crashed").exists()


def test_undecodable_frames_are_skipped_and_counted(paths: DataDir, catalog: Catalog) -> None:
    from dataclasses import replace

    from robot_agent.protocol import Intrinsics

    good = framesets(4)
    bad = [replace(good[1], depth_png=b"not a png"), replace(good[2], intrinsics=Intrinsics(320, 240, 1, 1, 1, 1))]
    rec = RecordingManager(paths, catalog)
    rec.start("sim1", {})
    for fs in [good[0], *bad, good[3]]:
        rec.on_frameset("sim1", fs, 0)
    summary = rec.stop("sim1")
    assert (summary["status"], summary["frames"], summary["lost_bad"], summary["lost"]) == ("complete", 2, 2, 2)
    topics, *_ = read_all(paths.root / summary["path"])
    assert [ros.frame_seq for _, ros in topics[m.TOPIC_FRAME]] == [1, 4]
    assert len(topics[m.TOPIC_COLOR]) == len(topics[m.TOPIC_DEPTH]) == 2  # nothing half-written
    events = [json.loads(r.data) for _, r in topics[m.TOPIC_EVENTS]]
    assert [e["seq"] for e in events if e["type"] == "bad_frame"] == [2, 3]
