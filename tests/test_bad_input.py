"""Bad input, everywhere: each case gets a clear error, and the server keeps running.

WebSocket messages that are not JSON, of the wrong shape or types, binary, or too big; path
traversal through every kind of id and through the static files; request bodies too big;
corrupt MCAP files imported through the API. After every case the server must still answer.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from server.cli.serve import WS_MAX_SIZE


def _alive(srv: Any) -> None:
    r = httpx.get(f"{srv.url}/api/health", timeout=5)
    assert r.status_code == 200 and r.json()["ok"], r.text


def _close_code(ws: Any) -> int | None:
    """Read until the server closes ``ws``; the code it closed with (fails if it never does)."""
    with pytest.raises(ConnectionClosed) as info:
        for _ in range(100):
            ws.recv(timeout=5)
    return info.value.rcvd.code if info.value.rcvd is not None else None


def _ws(srv: Any, path: str) -> Any:
    return connect(srv.url.replace("http://", "ws://") + path, max_size=None, open_timeout=5)


def _until(ws: Any, kind: str) -> dict[str, Any]:
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        m = json.loads(ws.recv(timeout=5))
        if m.get("type") == kind:
            return m
    raise AssertionError(f"no {kind} message")


BAD_CONTROL_MESSAGES = [
    "not json at all",
    "{",
    "[1, 2, 3]",
    '"a string"',
    "null",
    '{"type": ["intent"]}',
    '{"type": {"a": 1}}',
    '{"type": "intent", "intent": "level", "level": "abc"}',
    '{"type": "intent", "intent": "level", "level": Infinity}',
    '{"type": "intent", "intent": "level", "level": 1e999}',
    '{"type": "intent", "intent": "level", "level": NaN}',
    '{"type": "intent", "intent": "level", "level": [1]}',
    '{"type": "intent", "intent": 5, "cid": {"x": 1}}',
    '{"type": "intent", "intent": "warp"}',
    '{"type": "' + "x" * 3000 + '"}',
    "[" * 2000 + "]" * 2000,  # deeper than the JSON parser recurses
]


def test_control_socket_answers_bad_messages_with_errors_and_keeps_working(live_server: Any) -> None:
    with _ws(live_server, "/ws/control/sim1?name=fuzz") as ws:
        _until(ws, "role")
        for text in BAD_CONTROL_MESSAGES:
            ws.send(text)
            assert "message" in _until(ws, "error"), text
        # The same socket still drives.
        ws.send(json.dumps({"type": "intent", "intent": "level", "level": 2, "cid": 1}))
        assert _until(ws, "sent")["cid"] == 1
        ws.send(json.dumps({"type": "ping", "t": 5}))
        assert _until(ws, "pong")["t"] == 5
        ws.send('{"type": "ping", "t": {"deep": [[[[1]]]]}}')  # echoed as given, harmless
        assert _until(ws, "pong")["t"] == {"deep": [[[[1]]]]}
        assert live_server.services.control.channels["sim1"].level == 2
    _alive(live_server)


@pytest.mark.parametrize("path", ["/ws/control/sim1", "/ws/live/sim1"])
def test_oversized_frames_close_the_socket_with_1009(live_server: Any, path: str) -> None:
    with _ws(live_server, path) as ws:
        ws.send("x" * (WS_MAX_SIZE + 1))
        assert _close_code(ws) == 1009
    _alive(live_server)


def test_control_messages_over_4k_close_the_socket_with_1009(live_server: Any) -> None:
    from server.routes.control import MAX_MESSAGE

    with _ws(live_server, "/ws/control/sim1") as ws:
        _until(ws, "role")
        ws.send(json.dumps({"type": "ping", "t": "x" * MAX_MESSAGE}))
        assert _close_code(ws) == 1009
    _alive(live_server)


def test_binary_frames_on_the_control_socket_close_it_with_1003(live_server: Any) -> None:
    with _ws(live_server, "/ws/control/sim1") as ws:
        _until(ws, "role")
        ws.send(b"\x00\xff" * 100)
        assert _close_code(ws) == 1003
    _alive(live_server)


def test_live_socket_ignores_garbage_and_bad_robot_ids_are_refused(live_server: Any) -> None:
    with _ws(live_server, "/ws/live/sim1?flow=1") as ws:
        for msg in (b"\x00" * 1000, "not an ack", '{"ack": "x"}', "[]" * 100):
            ws.send(msg)
        ws.ping().wait(5)  # still open and served
    for bad in ("..%2F..%2Fetc", "a" * 65, "x%00y", "%20"):
        # Refused at the handshake: the app closes before accepting, which the client sees as HTTP 403.
        with pytest.raises(InvalidStatus) as refused:
            _ws(live_server, f"/ws/live/{bad}")
        assert refused.value.response.status_code == 403, bad
    _alive(live_server)


TRAVERSALS = ["..%2F..%2Fcatalog.db", "%2e%2e%2f%2e%2e%2fcatalog.db", "....//....//catalog.db",
              "%2Fetc%2Fpasswd", "..%5C..%5Ccatalog.db", "x%00.mcap", "%25", "%2A"]


def test_no_traversal_through_ids_files_or_static_paths(live_server: Any) -> None:
    secret = (Path(live_server.settings.data_dir) / "catalog.db").read_bytes()[:16]
    templates = ["/api/sessions/{}", "/api/sessions/{}/export.mcap", "/api/sessions/{}/thumbnail.jpg",
                 "/api/sessions/{}/frames/0/color.jpg", "/api/datasets/{}", "/api/runs/{}", "/api/runs/{}/report.html",
                 "/api/runs/x/files/{}", "/api/runs/x/files/plots/{}", "/api/jobs/{}/log", "/api/recording/{}",
                 "/api/robots/{}", "/api/live/{}/color.jpg", "/{}", "/js/{}", "/css/{}"]
    with httpx.Client(base_url=live_server.url, timeout=10) as c:
        for template in templates:
            for t in TRAVERSALS:
                r = c.get(template.format(t))
                assert r.status_code in (400, 404, 405, 409, 422), (template, t, r.status_code)
                assert secret not in r.content and b"root:x:0:0" not in r.content, (template, t)
        for template in ("/api/sessions/{}/export", "/api/datasets/{}/export", "/api/sessions/{}/restore",
                         "/api/runs/{}/cancel", "/api/runs/{}/export"):
            for t in TRAVERSALS:
                r = c.post(template.format(t), json={"format": "numpy"})
                assert r.status_code in (400, 404, 405, 409, 422), (template, t, r.status_code)
        assert not list(Path(live_server.settings.data_dir).parent.glob("*numpy*"))  # nothing written outside
        for raw in ("/../catalog.db", "/js/../../server/auth.py", "/%2e%2e/%2e%2e/etc/passwd"):
            r = c.get(raw)
            assert r.status_code in (400, 404), (raw, r.status_code)
            assert b"root:x:0:0" not in r.content and b"AuthStore" not in r.content, raw
    _alive(live_server)


def test_oversized_request_bodies_get_413(live_server: Any) -> None:
    big = b'{"operator": "' + b"x" * (2 * 1024 * 1024) + b'"}'
    r = httpx.post(f"{live_server.url}/api/recording/sim1/start", content=big,
                   headers={"Content-Type": "application/json"}, timeout=10)
    assert r.status_code == 413 and "bytes" in r.json()["detail"]

    def chunks() -> Any:
        for _ in range(40):
            yield b"x" * 65536

    r = httpx.post(f"{live_server.url}/api/recording/sim1/start", content=chunks(),
                   headers={"Content-Type": "application/json"}, timeout=10)
    assert r.status_code >= 400
    _alive(live_server)


def _recording(dir_: Path, n: int = 60) -> Path:
    """A real, complete steerlab MCAP of ``n`` synthetic frames."""
    from server.catalog.db import Catalog
    from server.recording import RecordingManager
    from server.synthetic.framesets import framesets
    from server.settings import DataDir

    paths = DataDir(dir_).ensure()
    cat = Catalog(paths.catalog)
    rec = RecordingManager(paths, cat)
    rec.start("src1", {"operator": "t"})
    for fs in framesets(n, distinct=4):
        rec.on_frameset("src1", fs, time.time_ns())
    row = rec.stop("src1")
    cat.close()
    return paths.root / row["path"]


def test_corrupt_mcap_imports_are_refused_with_a_reason(live_server: Any, tmp_path: Path) -> None:
    good = _recording(tmp_path / "src")
    data = good.read_bytes()
    damaged = {
        "empty.mcap": b"",
        "random.mcap": bytes(range(256)) * 64,
        "magic_only.mcap": data[:8],
        "flipped_records.mcap": data[:200] + bytes(b ^ 0xFF for b in data[200:400]) + data[400:],
        "flipped_chunk.mcap": data[:2000] + bytes(b ^ 0xFF for b in data[2000:2100]) + data[2100:],
    }
    # A file cut short keeps a readable prefix: like a recovered crash, it may be imported.
    truncated = {"half.mcap": data[: len(data) // 2], "no_footer.mcap": data[:-40]}
    imports = live_server.services.paths.imports
    with httpx.Client(base_url=live_server.url, timeout=60) as c:
        for name, content in {**damaged, **truncated}.items():
            (imports / name).write_bytes(content)
            r = c.post("/api/sessions/import", json={"path": name})
            if name in damaged:
                assert r.status_code == 422, (name, r.status_code, r.text[:300])
            else:
                assert r.status_code in (200, 422), (name, r.status_code, r.text[:300])
            if r.status_code >= 400:
                assert r.json()["detail"], name
            assert (imports / name).read_bytes() == content, f"{name}: the source was changed"
            _alive(live_server)
        (imports / "sub").mkdir()
        (imports / "sub" / "good.mcap").write_bytes(data)
        r = c.post("/api/sessions/import", json={"path": "sub/good.mcap"})
        assert r.status_code == 200, r.text
        listed = {f["name"] for f in c.get("/api/sessions/imports").json()["files"]}
        assert {"sub/good.mcap", "empty.mcap"} <= listed
        assert c.post("/api/sessions/import", json={"path": "missing.mcap"}).status_code == 404


def test_imports_only_read_the_imports_folder(live_server: Any, tmp_path: Path) -> None:
    """A signed-in operator cannot make the server read (or probe for) files outside imports/."""
    good = _recording(tmp_path / "src")
    imports = live_server.services.paths.imports
    (imports / "link.mcap").symlink_to(good)
    catalog = live_server.services.paths.catalog
    with httpx.Client(base_url=live_server.url, timeout=60) as c:
        for path in (str(good), "../catalog.db", "../../" + good.name, "sub/../../catalog.db", "link.mcap",
                     str(catalog), "/etc/passwd"):
            r = c.post("/api/sessions/import", json={"path": path})
            assert r.status_code == 403, (path, r.status_code, r.text[:200])
            assert "imports" in r.json()["detail"]
        assert c.post("/api/sessions/import", json={"path": "a\x00b"}).status_code in (400, 422)
        assert c.get("/api/sessions").json() == []
        _alive(live_server)
