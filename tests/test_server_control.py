"""The server with the real agent over loopback Zenoh: driving, the lease, stop on disconnect."""

from __future__ import annotations

import json
import queue
import threading
import time
from typing import Any, Callable

import pytest
from websockets.sync.client import connect

from robot_agent.protocol import State


class ControlClient:
    """A control WebSocket with a reader thread and a 10 Hz heartbeat, like the browser's."""

    def __init__(self, base_url: str, robot_id: str, name: str, heartbeat: bool = True) -> None:
        url = base_url.replace("http://", "ws://") + f"/ws/control/{robot_id}?name={name}"
        self.ws = connect(url, open_timeout=5).__enter__()
        self.messages: queue.Queue[dict[str, Any]] = queue.Queue()
        self.heartbeat = threading.Event()
        if heartbeat:
            self.heartbeat.set()
        self._closed = threading.Event()
        self._cid = 0
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self._beat, daemon=True).start()

    def _read(self) -> None:
        try:
            for raw in self.ws:
                self.messages.put(json.loads(raw))
        except Exception:  # noqa: BLE001 - closed
            pass

    def _beat(self) -> None:
        while not self._closed.wait(0.1):
            if self.heartbeat.is_set():
                try:
                    self.ws.send(json.dumps({"type": "ping", "t": time.time()}))
                except Exception:  # noqa: BLE001
                    return

    def send(self, **msg: Any) -> int:
        self._cid += 1
        msg.setdefault("cid", self._cid)
        self.ws.send(json.dumps(msg))
        return self._cid

    def expect(self, pred: Callable[[dict[str, Any]], bool], timeout: float = 5.0) -> dict[str, Any]:
        """The next message satisfying ``pred`` (others are skipped), or fail."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError("expected control message did not arrive")
            try:
                msg = self.messages.get(timeout=left)
            except queue.Empty:
                continue
            if pred(msg):
                return msg

    def close(self) -> None:
        self._closed.set()
        self.ws.close()


def _state(srv: Any, robot_id: str) -> State | None:
    r = srv.services.bridge.robot(robot_id, create=False)
    return None if r is None else r.state


def _wait_state(srv: Any, robot_id: str, pred: Callable[[State], bool], timeout: float) -> State:
    hit: list[State] = []

    def check() -> bool:
        st = _state(srv, robot_id)
        if st is not None and pred(st):
            hit.append(st)
            return True
        return False

    assert srv.services.bridge.wait_for(check, timeout), f"state of {robot_id} never matched"
    return hit[0]


@pytest.fixture
def rig(live_server: Any, start_agent: Callable[..., Any]) -> Any:
    agent = start_agent("sim1")
    _wait_state(live_server, "sim1", lambda st: st.pose is not None, 15)
    return live_server, agent


def test_drive_turns_robot_and_acks(rig: Any) -> None:
    srv, _agent = rig
    op = ControlClient(srv.url, "sim1", "alice")
    try:
        assert op.expect(lambda m: m["type"] == "role")["role"] == "operator"
        yaw0 = _state(srv, "sim1").pose[2]
        cid = op.send(type="intent", intent="level", level=3)
        op.send(type="intent", intent="go")
        sent = op.expect(lambda m: m["type"] == "sent" and m["cid"] == cid)
        ack = op.expect(lambda m: m["type"] == "ack" and m["seq"] >= sent["seq"])
        assert 0 < ack["rtt_ms"] < 1000
        st = _wait_state(srv, "sim1", lambda s: s.stop_reason is None and s.pose[2] - yaw0 > 0.05, 5)
        assert st.applied["angular"] == pytest.approx(0.3)
        assert st.applied["linear"] == pytest.approx(0.1)
        ctl = srv.services.control.status("sim1")
        assert ctl["going"] and ctl["level"] == 3 and ctl["operator"] == "alice"
        # Stepping right three times from 3 leaves it at 0; the robot then goes straight.
        for _ in range(3):
            op.send(type="intent", intent="right")
        _wait_state(srv, "sim1", lambda s: s.applied["angular"] == 0.0 and s.stop_reason is None, 3)
        op.send(type="intent", intent="stop")
        _wait_state(srv, "sim1", lambda s: s.stop_reason == "stop_command", 3)
    finally:
        op.close()


def test_second_operator_only_views_until_takeover(rig: Any) -> None:
    srv, _agent = rig
    alice = ControlClient(srv.url, "sim1", "alice")
    bob = ControlClient(srv.url, "sim1", "bob")
    try:
        assert alice.expect(lambda m: m["type"] == "role")["role"] == "operator"
        assert bob.expect(lambda m: m["type"] == "role")["role"] == "viewer"
        cid = bob.send(type="intent", intent="go")
        err = bob.expect(lambda m: m["type"] == "error" and m.get("cid") == cid)
        assert "viewer" in err["message"]
        assert not srv.services.control.status("sim1")["going"]
        alice.send(type="intent", intent="go")
        _wait_state(srv, "sim1", lambda s: s.stop_reason is None, 3)
        # Taking over is explicit, and stops the robot until the new operator says go.
        bob.send(type="takeover")
        assert bob.expect(lambda m: m["type"] == "role" and m["role"] == "operator")
        assert alice.expect(lambda m: m["type"] == "role" and m["role"] == "viewer")
        _wait_state(srv, "sim1", lambda s: s.stop_reason == "stop_command", 3)
        assert srv.services.control.status("sim1")["operator"] == "bob"
        # Any viewer may still hit the emergency stop.
        bob.send(type="intent", intent="go")
        _wait_state(srv, "sim1", lambda s: s.stop_reason is None, 3)
        alice.send(type="estop")
        _wait_state(srv, "sim1", lambda s: s.stop_reason == "stop_command", 3)
        assert srv.services.control.status("sim1")["stop_reason"] == "estop"
    finally:
        alice.close()
        bob.close()


@pytest.mark.parametrize("how", ["close", "quiet"])
def test_robot_stops_when_operator_goes_away(rig: Any, how: str) -> None:
    srv, agent = rig
    op = ControlClient(srv.url, "sim1", "alice")
    closed = False
    try:
        op.expect(lambda m: m["type"] == "role")
        op.send(type="intent", intent="go")
        _wait_state(srv, "sim1", lambda s: s.stop_reason is None, 3)
        t0 = time.time_ns()
        if how == "close":
            op.close()
            closed = True
        else:
            op.heartbeat.clear()
        st = _wait_state(srv, "sim1", lambda s: s.stop_reason is not None and s.stamp_ns > t0, 3)
        # Bound: 0.5 s operator timeout + 0.3 s agent cmd_timeout, plus one 10 Hz State period.
        assert (st.stamp_ns - t0) / 1e9 < 0.5 + agent.config.cmd_timeout + 0.1
        assert st.applied["linear"] == 0.0
        want = "operator_left" if how == "close" else "operator_quiet"
        assert srv.services.control.status("sim1")["stop_reason"] == want
    finally:
        if not closed:
            op.close()


def test_mode_switches_through_the_api_for_the_lease_holder_stopped_or_not(rig: Any) -> None:
    import httpx

    srv, _agent = rig
    op = ControlClient(srv.url, "sim1", "alice")
    try:
        assert op.expect(lambda m: m["type"] == "role")["role"] == "operator"
        url = f"{srv.url}/api/deploy/robots/sim1/mode"
        r = httpx.post(url, json={"mode": "teleop"}, timeout=10)  # stopped: still a switch, not a fault
        assert r.status_code == 200, r.text
        assert r.json()["autopilot"] is False and r.json()["mode"] == "stop"
        r = httpx.post(url, json={"mode": "autopilot"}, timeout=10)
        assert r.status_code == 200, r.text
        assert r.json()["autopilot"] is True and r.json()["mode"] == "autopilot"
        r = httpx.post(url, json={"mode": "teleop"}, timeout=10)  # going: back to the operator's steering
        assert r.status_code == 200 and r.json()["autopilot"] is False and r.json()["mode"] == "teleop"
        r = httpx.post(url, json={"mode": "stop"}, timeout=10)
        assert r.status_code == 200 and r.json()["going"] is False
    finally:
        op.close()
