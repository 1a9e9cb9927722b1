"""rosbag2 folders: `sessions export --rosbag2 DIR` read back by rosbags' folder reader, and
`sessions import BAG_DIR` (CLI and the Sessions page's API) of a bag rosbags wrote."""

from __future__ import annotations

from pathlib import Path

from click.testing import CliRunner

from server.catalog.db import Catalog
from server.curate.edit_rules import Edit
from server.curate.library import Library
from server.synthetic.session import record_session
from server.recording import ros2msgs as m
from server.settings import DataDir
from tests.test_import import write_ros2_bag


def sessions_cli(paths: DataDir, *args: str) -> object:
    from server.cli.sessions import sessions

    return CliRunner().invoke(sessions, [*args, "--data-dir", str(paths.root)])


def test_export_rosbag2_folder_reads_back_in_rosbags(lab: tuple[DataDir, Catalog], tmp_path: Path) -> None:
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    paths, cat = lab
    sid = record_session(paths, cat, 40)
    Library(paths, cat).add_edit(sid, Edit("exclude", 10, 15))
    bag = tmp_path / "bags" / "run1"
    r = sessions_cli(paths, "export", sid, "--rosbag2", str(bag))
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "run1_0.mcap"]
    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Reader(bag) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        types = {c.topic: c.msgtype for c in reader.connections}
        assert reader.message_count == sum(counts.values()) > 0
        assert counts[m.TOPIC_COLOR] == counts[m.TOPIC_DEPTH] == counts[m.TOPIC_DEPTH_INFO] == 35
        assert types[m.TOPIC_FRAME] == "steerlab_msgs/msg/FrameInfo" and types[m.TOPIC_TF_STATIC] == "tf2_msgs/msg/TFMessage"
        depth = next(c for c in reader.connections if c.topic == m.TOPIC_DEPTH)
        stamps = []
        for conn, t, raw in reader.messages(connections=[depth]):
            img = ts.deserialize_cdr(raw, conn.msgtype)
            assert img.encoding == "16UC1" and (img.width, img.height) == (240, 240)
            stamps.append(t)
        assert stamps == sorted(stamps) and len(stamps) == 35
    r = sessions_cli(paths, "export", sid, "--rosbag2", str(bag))
    assert r.exit_code != 0 and "already exists" in r.output  # not replaced without --force
    assert sessions_cli(paths, "export", sid, "--rosbag2", str(bag), "--force").exit_code == 0


def test_import_takes_a_rosbag2_folder(lab: tuple[DataDir, Catalog], tmp_path: Path) -> None:
    from server.catalog import sessions as S

    paths, cat = lab
    bag = write_ros2_bag(tmp_path, 20, width=640, height=480, float_depth=False).parent
    assert (bag / "metadata.yaml").is_file()
    r = sessions_cli(paths, "import", str(bag))
    assert r.exit_code == 0 and "imported 20 frames" in r.output, r.output
    assert "reading " in r.stderr and "writing " in r.stderr, r.stderr  # the two phases' progress lines
    assert "20/20 frames" in r.stderr and "messages" in r.stderr
    (sid,) = r.stdout.split()  # stdout: the new session's id alone, for scripts
    assert S.get(cat, sid) is not None


def test_import_rejects_a_folder_that_is_not_a_bag(lab: tuple[DataDir, Catalog], tmp_path: Path) -> None:
    paths, _ = lab
    (tmp_path / "empty").mkdir()
    r = sessions_cli(paths, "import", str(tmp_path / "empty"))
    assert r.exit_code == 1 and "without metadata.yaml" in r.output
    bag = write_ros2_bag(tmp_path, 5).parent
    next(bag.glob("*.mcap")).unlink()
    r = sessions_cli(paths, "import", str(bag))
    assert r.exit_code == 1 and "lacks its storage file" in r.output


def test_sessions_page_lists_and_imports_a_bag_folder(tmp_path: Path) -> None:
    import shutil

    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import Settings

    settings = Settings(data_dir=tmp_path / "data", auth=False)
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as client:  # Host is checked
        imports = DataDir(tmp_path / "data").ensure().imports
        bag = write_ros2_bag(tmp_path / "src", 12, float_depth=False).parent
        shutil.copytree(bag, imports / "tb3_bag")
        listing = client.get("/api/sessions/imports").json()["files"]
        assert [(f["name"], f["kind"]) for f in listing] == [("tb3_bag", "rosbag2")]
        res = client.post("/api/sessions/import", json={"path": "tb3_bag"})
        assert res.status_code == 200 and res.json()["frames"] == 12, res.text
        (imports / "plain").mkdir()
        assert client.post("/api/sessions/import", json={"path": "plain"}).status_code == 404
