"""The curation API on the real app under uvicorn: sessions, frames, edits, export, trash, import, datasets."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from server.catalog.db import Catalog
from server.synthetic.session import record_session
from server.settings import DataDir

@pytest.fixture
def curate_server(server_settings: Any) -> Iterator[Any]:
    """The real app on a data directory holding two recorded sessions."""
    from server.cli.serve import BackgroundServer

    paths = DataDir(Path(server_settings.data_dir)).ensure()
    cat = Catalog(paths.catalog)
    a = record_session(paths, cat, 90, world="office", labels=[0.1] * 90)
    b = record_session(paths, cat, 45, robot_id="sim2", seed=5)
    cat.close()
    with BackgroundServer(server_settings) as srv:
        srv.sessions = (a, b)
        srv.paths = paths
        yield srv


def test_sessions_list_view_and_frames(curate_server: Any) -> None:
    a, b = curate_server.sessions
    with httpx.Client(base_url=curate_server.url, timeout=30) as c:
        rows = c.get("/api/sessions").json()
        assert {r["id"] for r in rows} == {a, b}
        r = next(r for r in rows if r["id"] == a)
        for key in ("started_at", "robot_id", "world", "duration_s", "frames", "bytes", "label_histogram", "recovered",
                    "thumbnail", "edits", "file_exists"):
            assert key in r, key
        assert r["label_histogram"]["0.1"] == 90 and r["frames"] == 90
        assert [x["id"] for x in c.get("/api/sessions", params={"q": "sim2"}).json()] == [b]
        assert [x["id"] for x in c.get("/api/sessions", params={"q": "office"}).json()] == [a]
        by_frames = c.get("/api/sessions", params={"sort": "frames", "desc": "false"}).json()
        assert [x["id"] for x in by_frames] == [b, a]
        assert c.get("/api/sessions", params={"sort": "nope"}).status_code == 400
        assert c.get("/api/sessions/nope").status_code == 404

        tl = c.get(f"/api/sessions/{a}/timeline").json()
        assert tl["n"] == 90 and len(tl["t_s"]) == 90 and tl["applied"] == [0.1] * 90
        kinds = {m["type"] for m in tl["markers"]}
        assert {"collision", "watchdog"} <= kinds, tl["markers"]
        assert len(tl["sent"]["t_s"]) > 0
        img = c.get(f"/api/sessions/{a}/frames/17/color.jpg")
        assert img.status_code == 200 and img.headers["content-type"] == "image/jpeg" and img.content[:2] == b"\xff\xd8"
        d = c.get(f"/api/sessions/{a}/frames/17/depth.png")
        import cv2

        depth = cv2.imdecode(np.frombuffer(d.content, np.uint8), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.shape == (240, 240)
        assert c.get(f"/api/sessions/{a}/frames/17/depth.jpg").headers["content-type"] == "image/jpeg"
        assert c.get(f"/api/sessions/{a}/frames/90/color.jpg").status_code == 404
        assert c.get(f"/api/sessions/{a}/thumbnail.jpg").content[:2] == b"\xff\xd8"


def test_edits_undo_redo_labels_and_export(curate_server: Any) -> None:
    a, _ = curate_server.sessions
    base = f"/api/sessions/{a}"
    with httpx.Client(base_url=curate_server.url, timeout=30) as c:
        r = c.post(f"{base}/edits", json={"kind": "trim", "start": 5, "end": 85})
        assert r.status_code == 200 and r.json()["effective"] == 80 and r.json()["edits"][0]["removes"] == 10
        assert c.post(f"{base}/edits", json={"kind": "exclude", "start": 20, "end": 30}).json()["effective"] == 70
        r = c.post(f"{base}/edits", json={"kind": "relabel", "start": 40, "end": 50, "angular": -0.3})
        assert r.json()["edits"][-1]["changes"] == 10 and r.json()["relabeled"] == 10
        bad = c.post(f"{base}/edits", json={"kind": "exclude", "start": 25, "end": 35})
        assert bad.status_code == 422 and "overlaps exclude" in bad.json()["detail"]
        bad = c.post(f"{base}/edits", json={"kind": "relabel", "start": 45, "end": 60, "angular": 0.2})
        assert bad.status_code == 422 and "overlaps relabel" in bad.json()["detail"]
        bad = c.post(f"{base}/edits", json={"kind": "exclude", "start": 80, "end": 95})
        assert bad.status_code == 422 and "<= 90" in bad.json()["detail"]
        bad = c.post(f"{base}/edits", json={"kind": "relabel", "start": 1, "end": 3, "angular": 0.05})
        assert bad.status_code == 422 and "steering level" in bad.json()["detail"]
        assert c.post(f"{base}/edits", json={"kind": "exclude", "start": "x", "end": 3}).status_code == 422

        r = c.post(f"{base}/edits/undo").json()
        assert r["undone"]["kind"] == "relabel" and r["effective"] == 70 and r["can_redo"] == 1
        r = c.post(f"{base}/edits/redo").json()
        assert r["redone"]["kind"] == "relabel" and r["relabeled"] == 10

        sh = c.get(f"{base}/labels", params={"shift_ms": 100}).json()
        assert sh["before"]["-0.3"] == 10 and sh["before"]["0.1"] == 60
        assert sh["after"]["-0.3"] == 10 and sh["changed"] == 6  # 3 frames at each end of the relabel
        assert c.get(f"{base}/labels", params={"shift_ms": 5000}).status_code == 400

        ex = c.post(f"{base}/export")
        assert ex.status_code == 200 and ex.json()["frames"] == 70
        dl = c.get(ex.json()["url"])
        assert dl.status_code == 200 and dl.content[:8] == b"\x89MCAP0\r\n"


def test_trash_restore_and_bad_files(curate_server: Any) -> None:
    a, b = curate_server.sessions
    paths = curate_server.paths
    with httpx.Client(base_url=curate_server.url, timeout=30) as c:
        r = c.delete(f"/api/sessions/{b}")
        assert r.status_code == 200 and r.json()["deleted_at"] and r.json()["path"].startswith("trash/")
        assert (paths.trash / f"{b}.mcap").exists() and not (paths.recordings / f"{b}.mcap").exists()
        assert [x["id"] for x in c.get("/api/sessions").json()] == [a]
        assert [x["id"] for x in c.get("/api/sessions", params={"deleted": True}).json()] == [b]
        assert c.delete(f"/api/sessions/{b}").status_code == 409
        assert c.post(f"/api/sessions/{b}/edits", json={"kind": "trim", "start": 0, "end": 3}).status_code == 409
        assert c.get(f"/api/sessions/{b}/frames/3/color.jpg").status_code == 200  # viewable in the trash
        assert c.post(f"/api/sessions/{b}/restore").json()["deleted_at"] is None
        assert (paths.recordings / f"{b}.mcap").exists()

        rec = paths.recordings / f"{b}.mcap"
        data = rec.read_bytes()
        rec.write_bytes(b"garbage" + data[7:])
        r = c.get(f"/api/sessions/{b}/timeline")
        assert r.status_code == 422 and "corrupt" in r.json()["detail"]
        rec.unlink()
        r = c.get(f"/api/sessions/{b}/timeline")
        assert r.status_code == 404 and "recording file missing" in r.json()["detail"]
        assert c.get(f"/api/sessions/{b}").json()["file_exists"] is False
        r = c.post("/api/datasets", json={"sessions": [b]})
        assert r.status_code == 404 and "missing" in r.json()["detail"]


def test_import_and_dataset_build_job(curate_server: Any, tmp_path: Path) -> None:
    from tests.test_import import write_ros2_bag

    a, b = curate_server.sessions
    bag = write_ros2_bag(curate_server.paths.imports, n=12).relative_to(curate_server.paths.imports).as_posix()
    with httpx.Client(base_url=curate_server.url, timeout=60) as c:
        r = c.post("/api/sessions/import", json={"path": bag, "color_topic": "/rgb/image_raw",
                                                  "depth_topic": "/depth/image_raw", "cmd_topic": "/cmd_vel"})
        assert r.status_code == 200, r.text
        imported = r.json()["session_id"]
        assert r.json()["frames"] == 12
        bad = c.post("/api/sessions/import", json={"path": bag, "color_topic": "/nope"})
        assert bad.status_code == 422 and "not in the file" in bad.json()["detail"]
        assert c.post("/api/sessions/import", json={"path": "none.mcap"}).status_code == 404

        pv = c.post("/api/datasets/preview", json={"sessions": [a, imported], "latency_shift_ms": 0}).json()
        assert pv["frames_after"] == 90 + 12
        assert c.post("/api/datasets", json={"sessions": [a], "split": "diagonal"}).status_code == 422
        job = c.post("/api/datasets", json={"sessions": [a, b, imported], "name": "api", "split": "random", "seed": 2,
                                            "latency_shift_ms": 0})
        assert job.status_code == 200, job.text
        jid = job.json()["id"]
        assert curate_server.services.jobs.wait(jid, timeout=60).kind == "dataset_build"
        st = c.get(f"/api/datasets/jobs/{jid}").json()
        assert st["status"] == "done", st
        ds = c.get(f"/api/datasets/{st['dataset_id']}").json()
        assert ds["frames"] == 90 + 45 + 12 and ds["card"]["split"]["mode"] == "random" and ds["name"] == "api"
        assert [d["id"] for d in c.get("/api/datasets").json()] == [ds["id"]]
        ex = c.post(f"/api/datasets/{ds['id']}/export", json={"format": "numpy"})  # a job, with progress
        assert ex.status_code == 202 and ex.json()["job"]["kind"] == "dataset_export" and not ex.json()["existing"]
        eid = ex.json()["job"]["id"]
        assert curate_server.services.jobs.wait(eid, timeout=60).status == "done"
        st = c.get(f"/api/datasets/jobs/{eid}").json()
        assert st["status"] == "done" and st["done"] == st["total"] == ds["frames"] and st["unit"] == "frames"
        assert st["path"] == ex.json()["path"] and Path(st["path"]).is_dir() and len(list(Path(st["path"], "color").iterdir())) == ds["frames"]
        again = c.post(f"/api/datasets/{ds['id']}/export", json={"format": "numpy"})
        assert again.status_code == 200 and again.json()["existing"] and again.json()["job"] is None
        assert c.post(f"/api/datasets/{ds['id']}/export", json={"format": "tfrecord"}).status_code == 422
        assert c.get("/api/datasets/nope").status_code == 404
