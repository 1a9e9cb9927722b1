"""Import: a ROS 2 bag written by rosbags (MCAP storage) and one of our own files become sessions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from server.catalog import sessions as S
from server.catalog.db import Catalog
from server.curate.frames import FrameReader, build_index
from server.curate.importer import ImportError_, TopicMap, import_mcap
from server.synthetic.session import record_session
from server.settings import DataDir

T0 = 1_700_000_000_000_000_000


def write_ros2_bag(folder: Path, n: int = 30, *, width: int = 320, height: int = 240, float_depth: bool = True,
                   extra_image: bool = False) -> Path:  # fmt: skip
    """A rosbag2 MCAP with bgr8 color, 32FC1 (m) depth 4 ms later, Twist at 20 Hz and CameraInfo."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Image, Header, Time = ts.types["sensor_msgs/msg/Image"], ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    Twist, Vector3 = ts.types["geometry_msgs/msg/Twist"], ts.types["geometry_msgs/msg/Vector3"]
    CameraInfo, ROI = ts.types["sensor_msgs/msg/CameraInfo"], ts.types["sensor_msgs/msg/RegionOfInterest"]

    def header(ns: int, frame: str) -> object:
        return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)

    bag = folder / "bag"
    rng = np.random.default_rng(1)
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c_rgb = w.add_connection("/rgb/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        c_dep = w.add_connection("/depth/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        c_cmd = w.add_connection("/cmd_vel", "geometry_msgs/msg/Twist", typestore=ts)
        c_inf = w.add_connection("/rgb/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        c_ir = w.add_connection("/ir/image", "sensor_msgs/msg/Image", typestore=ts) if extra_image else None
        events = []
        for i in range(n):
            t = T0 + i * 33_333_333
            bgr = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
            bgr[:, :, 0] = 200  # a blue tint, to check the bgr8 -> RGB conversion
            events.append((t, c_rgb, Image(header=header(t, "cam"), height=height, width=width, encoding="bgr8",
                                            is_bigendian=0, step=width * 3, data=bgr.reshape(-1))))
            m = np.full((height, width), 1.5 + 0.01 * i, np.float32)
            m[0, 0] = np.nan
            if float_depth:
                dep = Image(header=header(t + 4_000_000, "cam"), height=height, width=width, encoding="32FC1",
                            is_bigendian=0, step=width * 4, data=m.view(np.uint8).reshape(-1))
            else:
                mm = (np.nan_to_num(m, nan=0.0) * 1000).astype(np.uint16)
                dep = Image(header=header(t + 4_000_000, "cam"), height=height, width=width, encoding="16UC1",
                            is_bigendian=0, step=width * 2, data=mm.view(np.uint8).reshape(-1))
            events.append((t + 4_000_000, c_dep, dep))
            if c_ir is not None:
                events.append((t, c_ir, Image(header=header(t, "ir"), height=2, width=2, encoding="mono8", is_bigendian=0,
                                              step=2, data=np.zeros(4, np.uint8))))
        for j in range(int(n * 33.3 / 50) + 2):
            t = T0 - 20_000_000 + j * 50_000_000
            ang = [-0.2, 0.0, 0.3][j % 3]
            events.append((t, c_cmd, Twist(linear=Vector3(x=0.1, y=0.0, z=0.0), angular=Vector3(x=0.0, y=0.0, z=ang))))
        K = np.array([250.0, 0, 160, 0, 250, 120, 0, 0, 1])
        events.append((T0, c_inf, CameraInfo(header=header(T0, "cam"), height=height, width=width, distortion_model="plumb_bob",
                                             d=np.zeros(5), k=K, r=np.eye(3).reshape(-1), p=np.zeros(12), binning_x=0,
                                             binning_y=0, roi=ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))))
        for t, conn, msg in sorted(events, key=lambda e: e[0]):
            w.write(conn, t, ts.serialize_cdr(msg, conn.msgtype))
    return next(bag.glob("*.mcap"))


def test_import_ros2_bag_pairs_by_time_and_converts(lab: tuple[DataDir, Catalog], tmp_path: Path) -> None:
    paths, cat = lab
    src = write_ros2_bag(tmp_path, n=30)
    res = import_mcap(paths, cat, src, TopicMap(color="/rgb/image_raw", depth="/depth/image_raw", cmd="/cmd_vel"))
    assert res.kind == "ros2" and res.frames == 30, res
    assert res.topics["camera_info"] == "/rgb/camera_info"
    row = S.get(cat, res.session_id)
    assert row is not None and row.status == "complete" and row.frames == 30
    idx = build_index(paths.root / row.path)
    assert (idx.width, idx.height) == (320, 240)
    # label = last command at or before capture: commands every 50 ms from T0-20ms cycle -0.2, 0, 0.3
    for i in range(idx.n):
        t = T0 + i * 33_333_333
        j = (t - (T0 - 20_000_000)) // 50_000_000
        assert idx.angular[i] == pytest.approx([-0.2, 0.0, 0.3][j % 3])
    with FrameReader(paths.root / row.path, idx) as r:
        d = r.depth_mm(5)
        assert d[0, 0] == 0  # NaN metres -> invalid
        assert d[10, 10] == round((1.5 + 0.05) * 1000)
        from robot_agent.codec import decode_color

        rgb = decode_color(r.color_jpeg(0))
        assert rgb[..., 2].mean() > 180  # blue channel stays blue after bgr8 -> RGB
    meta = idx.metadata["steerlab.session"]
    assert "bag" in meta["imported_from"] or meta["imported_from"].endswith(".mcap")


def test_import_guesses_unique_topics_and_explains_ambiguity(lab: tuple[DataDir, Catalog], tmp_path: Path) -> None:
    paths, cat = lab
    src = write_ros2_bag(tmp_path, n=8, float_depth=False)
    assert import_mcap(paths, cat, src).frames == 8  # names say which Image is depth and which is color
    src2 = write_ros2_bag(tmp_path / "b", n=4, extra_image=True)
    with pytest.raises(ImportError_, match="color topic"):
        import_mcap(paths, cat, src2)
    with pytest.raises(ImportError_, match="not in the file"):
        import_mcap(paths, cat, src2, TopicMap(color="/nope"))
    with pytest.raises(ImportError_, match="expected one of"):
        import_mcap(paths, cat, src2, TopicMap(color="/cmd_vel", depth="/depth/image_raw"))


def test_import_rejects_files_without_needed_topics(lab: tuple[DataDir, Catalog], tmp_path: Path) -> None:
    paths, cat = lab
    bad = tmp_path / "junk.mcap"
    bad.write_bytes(b"not an mcap at all")
    with pytest.raises(ImportError_, match="not a readable MCAP"):
        import_mcap(paths, cat, bad)
    from mcap_ros2.writer import Writer

    only_cmd = tmp_path / "cmd.mcap"
    with open(only_cmd, "wb") as f:
        w = Writer(f)
        sch = w.register_msgdef("std_msgs/msg/String", "string data\n")
        w.write_message("/chatter", sch, {"data": "hi"}, log_time=1, publish_time=1)
        w.finish()
    with pytest.raises(ImportError_, match="depth topic: no topic fits"):
        import_mcap(paths, cat, only_cmd)


def test_import_our_own_layout_reproduces_frames(lab: tuple[DataDir, Catalog]) -> None:
    paths, cat = lab
    sid = record_session(paths, cat, 24)
    src = paths.root / S.get(cat, sid).path
    res = import_mcap(paths, cat, src)
    assert res.kind == "steerlab" and res.frames == 24 and res.session_id != sid
    a, b = build_index(src), build_index(paths.root / S.get(cat, res.session_id).path)
    assert np.array_equal(a.seq, b.seq) and np.array_equal(a.angular, b.angular) and np.array_equal(a.capture_ns, b.capture_ns)
    assert len(b.sent_ns) == len(a.sent_ns) and len(b.state_ns) == len(a.state_ns)
    with FrameReader(src, a) as ra, FrameReader(paths.root / S.get(cat, res.session_id).path, b) as rb:
        assert ra.color_jpeg(7) == rb.color_jpeg(7)
        assert np.array_equal(ra.depth_mm(7), rb.depth_mm(7))


def _phases(calls: list[tuple[str, int, int]]) -> dict[str, list[tuple[int, int]]]:
    out: dict[str, list[tuple[int, int]]] = {}
    for phase, done, total in calls:
        out.setdefault(phase, []).append((done, total))
    return out


def test_import_reports_progress_per_phase(lab: tuple[DataDir, Catalog], tmp_path: Path) -> None:
    """A ROS 2 bag reports its messages read (total from the file's statistics), then its frames
    written; our own layout reports frames written. Counts only grow and end at the total."""
    paths, cat = lab
    src = write_ros2_bag(tmp_path, n=40)
    calls: list[tuple[str, int, int]] = []
    res = import_mcap(paths, cat, src, TopicMap(color="/rgb/image_raw", depth="/depth/image_raw", cmd="/cmd_vel"),
                      progress=lambda *a: calls.append(a))  # fmt: skip
    phases = _phases(calls)
    assert list(phases) == ["reading", "writing"] and calls[0][0] == "reading"
    reading, writing = phases["reading"], phases["writing"]
    from mcap.reader import make_reader

    with open(src, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    wanted = {"/rgb/image_raw", "/depth/image_raw", "/cmd_vel", "/rgb/camera_info"}
    n_msgs = sum(n for cid, n in summary.statistics.channel_message_counts.items() if summary.channels[cid].topic in wanted)
    assert reading[0] == (0, n_msgs) and reading[-1] == (n_msgs, n_msgs) and len(reading) > 2
    assert [d for d, _ in reading] == sorted(d for d, _ in reading)
    assert writing[0] == (0, 40) and writing[-1] == (40, 40) == (res.frames, res.frames)
    assert [d for d, _ in writing] == sorted(d for d, _ in writing) and len(writing) > 2

    calls.clear()
    mine = import_mcap(paths, cat, paths.root / S.get(cat, res.session_id).path, progress=lambda *a: calls.append(a))
    phases = _phases(calls)
    assert list(phases) == ["writing"] and phases["writing"][0] == (0, 40) and phases["writing"][-1] == (40, 40)
    assert mine.frames == 40


def test_import_progress_route_shows_imports_in_flight(tmp_path: Path) -> None:
    """The Sessions page polls ``/api/sessions/imports/progress`` while an import runs: it lists
    what the import reported and forgets the import when it ends."""
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import Settings

    with TestClient(create_app(Settings(data_dir=tmp_path / "data", auth=False)), base_url="http://127.0.0.1") as client:
        assert client.get("/api/sessions/imports/progress").json() == []
        tracker = client.app.state.services.imports  # type: ignore[attr-defined]
        report = tracker.begin("big.mcap")
        report("reading", 160, 900)
        (row,) = client.get("/api/sessions/imports/progress").json()
        assert (row["path"], row["phase"], row["done"], row["total"]) == ("big.mcap", "reading", 160, 900)
        tracker.end("big.mcap")
        imports = DataDir(tmp_path / "data").ensure().imports
        name = write_ros2_bag(imports, 12, float_depth=False).relative_to(imports).as_posix()
        r = client.post("/api/sessions/import", json={"path": name})
        assert r.status_code == 200 and r.json()["frames"] == 12, r.text
        assert client.get("/api/sessions/imports/progress").json() == []  # ended, success or not
        assert client.post("/api/sessions/import", json={"path": name, "color_topic": "/nope"}).status_code == 422
        assert client.get("/api/sessions/imports/progress").json() == []
