"""The REST API, live frames and the system graph, against the real agent on the sim."""

from __future__ import annotations

import threading
from typing import Any, Callable

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

from robot_agent.codec import decode_color
from server.link.live import unpack_frame


def test_health_robots_and_openapi(sim_server: Any) -> None:
    with httpx.Client(base_url=sim_server.url, timeout=5) as http:
        h = http.get("/api/health").json()
        assert h["ok"] and h["zenoh"]["open"] and h["robots"] == 1 and h["recording"]
        robots = http.get("/api/robots").json()
        assert [r["robot_id"] for r in robots] == ["sim1"]
        r = robots[0]
        assert r["alive"] and r["state"]["robot_id"] == "sim1" and r["state"]["pose"] is not None
        assert http.get("/api/robots/sim1").json()["robot_id"] == "sim1"
        assert http.get("/api/robots/nobody").status_code == 404
        assert http.get("/api/robots/bad%20id").status_code == 422
        paths = http.get("/openapi.json").json()["paths"]
        for p in ("/api/robots", "/api/system", "/api/recording/{robot_id}/start", "/api/control/{robot_id}/estop"):
            assert p in paths
        assert http.get("/docs").status_code == 200
        page = http.get("/")
        assert page.status_code == 200 and "/js/app.js" in page.text


def test_live_socket_sends_newest_frames(sim_server: Any) -> None:
    url = sim_server.url.replace("http://", "ws://") + "/ws/live/sim1?flow=0"
    with connect(url, open_timeout=5, max_size=None) as ws:
        frames = [unpack_frame(ws.recv(timeout=5)) for _ in range(4)]
    seqs = [h["seq"] for h, _, _ in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == 4
    header, color, depth = frames[-1]
    assert header["capture_ns"] <= header["received_ns"] <= header["sent_ns"]
    assert color[:2] == b"\xff\xd8" and depth[:2] == b"\xff\xd8"
    img = decode_color(color)
    assert img.shape == (240, 240, 3) and img.std() > 1  # a rendered scene, not a blank
    assert decode_color(depth).shape == (240, 240, 3)
    assert sim_server.services.live_viewers["sim1"] in (0, 1)


def test_slow_viewer_gets_latest_not_a_backlog(sim_server: Any) -> None:
    """A viewer that stops reading for a while then resumes sees a fresh frame, not old ones."""
    url = sim_server.url.replace("http://", "ws://") + "/ws/live/sim1?depth=0"
    with connect(url, open_timeout=5, max_size=None) as ws:
        first = unpack_frame(ws.recv(timeout=5))[0]
        ws.send('{"ack": %d}' % first["seq"])
        # Stand still for ~20 frame periods, measured by the robot's own frame counter.
        robot = sim_server.services.bridge.robot("sim1")
        start = robot.frames
        done = threading.Event()
        sim_server.services.bridge.add_frame_listener(lambda *_: done.set() if robot.frames >= start + 20 else None)
        assert done.wait(10)
        newest = robot.latest.get()[1].seq
        # At most IN_FLIGHT (2) frames were in flight; the one after them is current.
        seqs = []
        for _ in range(3):
            seqs.append(unpack_frame(ws.recv(timeout=5))[0]["seq"])
            ws.send('{"ack": %d}' % seqs[-1])
    assert seqs[-1] >= newest
    assert seqs[-1] - first["seq"] >= 20
    assert len(seqs) == 3


def test_system_graph_counts_rates_and_decode_errors(sim_server: Any, zenoh_endpoint: str) -> None:
    from robot_agent.zenoh_config import connector

    bridge = sim_server.services.bridge
    rogue = connector(zenoh_endpoint).open()
    try:
        topo = sim_server.services.topology
        rogue.put("steerlab/sim1/frames", b"not a frameset")
        rogue.put("steerlab/sim1/state", b"STL\x01\x03{bad json")
        # Both garbage messages are counted; the bridge logs and carries on.
        assert bridge.wait_for(lambda: bridge.decode_errors >= 2, 5)
        assert bridge.decode_errors == 2
    finally:
        rogue.close()
    with httpx.Client(base_url=sim_server.url, timeout=5) as http:
        data = http.get("/api/system").json()
    assert {n["id"] for n in data["nodes"]} == {"server", "sim1"}
    edges = {e["key"]: e for e in data["edges"]}
    frames = edges["steerlab/sim1/frames"]
    assert frames["source"] == "sim1" and frames["target"] == "server"
    assert frames["rate_hz"] > 5 and frames["bandwidth_bps"] > 1e5 and frames["decode_errors"] == 1
    assert edges["steerlab/sim1/state"]["decode_errors"] == 1
    # The sim keeps streaming (and, on a loaded machine, dropping), so the count read later is no smaller.
    assert 0 <= frames["drops"] <= topo.drops("steerlab/sim1/frames", "sim1")
    # The robot still streams after the garbage.
    n = bridge.robot("sim1").frames
    assert bridge.wait_for(lambda: bridge.robot("sim1").frames > n + 2, 5)


def test_record_start_status_stop_listed(sim_server: Any) -> None:
    with httpx.Client(base_url=sim_server.url, timeout=10) as http:
        assert http.get("/api/recording/sim1").json() is None
        started = http.post("/api/recording/sim1/start", json={"operator": "alice"}).json()
        sid = started["session_id"]
        assert http.post("/api/recording/sim1/start", json={}).status_code == 409
        bridge = sim_server.services.bridge
        n = bridge.robot("sim1").frames
        assert bridge.wait_for(lambda: bridge.robot("sim1").frames >= n + 10, 10)
        st = http.get("/api/recording/sim1").json()
        assert st["session_id"] == sid and st["elapsed_s"] > 0
        summary = http.post("/api/recording/sim1/stop").json()
        assert http.post("/api/recording/sim1/stop").status_code == 404
        listed = http.get("/api/recording/sim1/sessions").json()
    assert listed[0]["id"] == sid and listed[0]["status"] != "recording"
    assert listed[0]["frames"] >= 5 and listed[0]["operator"] == "alice"
    assert (sim_server.services.paths.root / listed[0]["path"]).stat().st_size > 1000
    assert summary is not None


def test_estop_over_rest_without_a_lease(sim_server: Any) -> None:
    with httpx.Client(base_url=sim_server.url, timeout=5) as http:
        ctl = http.post("/api/control/sim1/estop").json()
    assert ctl["going"] is False and ctl["stop_reason"] == "estop"
    bridge = sim_server.services.bridge
    assert bridge.wait_for(lambda: bridge.robot("sim1").state.stop_reason == "stop_command", 3)
    assert np.isfinite(bridge.robot("sim1").state.pose[2])


def test_several_robots_listed_and_driven_apart(live_server: Any, start_agent: Callable[..., Any]) -> None:
    """Two agents: both discovered; driving one leaves the other alone; one leaving shows offline."""
    from tests.test_server_control import ControlClient

    bridge = live_server.services.bridge
    start_agent("sim1", rate_hz=15)
    other = start_agent("sim2", rate_hz=15)

    def both_reporting() -> bool:
        rs = {r.robot_id: r for r in bridge.list_robots()}
        return all(k in rs and rs[k].alive and rs[k].state is not None for k in ("sim1", "sim2"))

    assert bridge.wait_for(both_reporting, 20)
    op = ControlClient(live_server.url, "sim2", "carol")
    try:
        op.expect(lambda m: m["type"] == "role" and m["role"] == "operator")
        op.send(type="intent", intent="go")
        assert bridge.wait_for(lambda: bridge.robot("sim2").state.stop_reason is None, 5)
        assert bridge.robot("sim1").state.stop_reason == "no_command"
        with httpx.Client(base_url=live_server.url, timeout=5) as http:
            robots = {r["robot_id"]: r for r in http.get("/api/robots").json()}
        assert robots["sim2"]["control"]["operator"] == "carol" and robots["sim1"]["control"] is None
    finally:
        op.close()
    other.stop()  # its liveliness token goes with its session
    assert bridge.wait_for(lambda: not bridge.robot("sim2").alive, 10)
    assert bridge.robot("sim1").alive


def test_websockets_refuse_other_sites_pages(sim_server: Any) -> None:
    """A page on another origin must not be able to drive or watch the robot."""
    from websockets.exceptions import InvalidStatus

    base = sim_server.url.replace("http://", "ws://")
    for path in ("/ws/control/sim1", "/ws/live/sim1"):
        with pytest.raises(InvalidStatus):
            connect(base + path, origin="http://evil.example", open_timeout=5).__enter__()
        with connect(base + path, origin=sim_server.url, open_timeout=5) as ws:
            assert ws.recv(timeout=5)
    assert sim_server.services.control.status("sim1")["operator"] is None


def test_depth_is_colorized_once_per_frame_however_many_viewers_ask(monkeypatch: Any) -> None:
    """Every viewer asks for the same frame at once; colorizing it on several threads in
    parallel wasted the CPU the event loop needed. One computes, the others get its result."""
    import threading

    from server.link import live
    from server.synthetic.framesets import framesets

    calls: list[int] = []
    real = live.colorized_depth_jpeg

    def counted(png: bytes, *args: Any) -> bytes:
        calls.append(1)
        return real(png, *args)

    monkeypatch.setattr(live, "colorized_depth_jpeg", counted)
    cache = live.DepthCache()
    fs = next(iter(framesets(1, seed=1)))
    start = threading.Barrier(8)
    got: list[bytes] = []

    def viewer() -> None:
        start.wait()
        got.append(cache.get("sim1", fs))

    threads = [threading.Thread(target=viewer) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and len(set(got)) == 1 and len(got) == 8 and got[0][:2] == b"\xff\xd8"  # one JPEG
    assert cache.cached("sim1", fs.seq) == got[0] and cache.cached("sim1", fs.seq + 1) is None
