"""The network between server and agent is cut for 5 s, then restored.

Server and agent run as processes in two network namespaces of their own, joined by a veth
pair (10.77.0.1 <-> 10.77.0.2); the cut is ``ip link set <agent end> down`` inside the agent's
namespace. Nothing outside these namespaces is touched. What must hold:

- the robot stops within ``cmd_timeout`` of the cut (its own watchdog: no commands arrive);
- the server notices (no State) and stops driving it, so when the link comes back the robot
  stays stopped until the operator says go again;
- both sides reconnect, and the recording goes on in the same session with the loss marked
  (``robot_lost``/``robot_back`` events and a frame ``gap``).

Needs root (network namespaces); skips with the reason otherwise.
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator, NoReturn

import pytest

ROOT = Path(__file__).resolve().parents[1]
SERVER_IP, AGENT_IP = "10.77.0.1", "10.77.0.2"
CUT_S = float(os.environ.get("STEERLAB_NETNS_CUT_S", "5"))  # longer than the 10 s Zenoh lease: try 15

SERVER_DRIVER = r'''
import json, sys, threading, time
from pathlib import Path
import httpx
from websockets.sync.client import connect
from robot_agent.zenoh_config import listener
from server.cli.serve import BackgroundServer, free_port
from server.settings import Settings
from server.recording.summary import decoded

def say(**kw):
    print(json.dumps({"t": time.time(), **kw}), flush=True)

s = Settings(data_dir=Path(sys.argv[1]), host="127.0.0.1", port=free_port(), zenoh=listener(sys.argv[2]),
             robot_lost_s=1.0, recording_lost_timeout_s=60.0, auth=False)
with BackgroundServer(s) as srv:
    sv, rid, url = srv.services, "net1", srv.url
    ok = sv.bridge.wait_for(lambda: (r := sv.bridge.robot(rid, create=False)) is not None and r.alive
                            and r.state is not None, 60)
    if not ok:
        say(error="agent never came up"); sys.exit(1)
    sid = httpx.post(f"{url}/api/recording/{rid}/start", json={"operator": "t"}, timeout=10).json()["session_id"]
    ws = connect(url.replace("http://", "ws://") + f"/ws/control/{rid}?name=op")
    stop = threading.Event()
    def pings():
        while not stop.wait(0.1):
            ws.send('{"type":"ping"}')
    def drain():  # read everything: an unread socket stops answering the server's keepalive pings
        try:
            for _ in ws:
                pass
        except Exception:
            pass
    threading.Thread(target=pings, daemon=True).start()
    threading.Thread(target=drain, daemon=True).start()
    ws.send(json.dumps({"type": "intent", "intent": "go", "cid": 1}))
    gate = threading.Event()
    while sv.recorder.status(rid)["frames"] < 30:
        gate.wait(0.05)
    say(ready=True, session_id=sid)
    sys.stdin.readline()  # the test cuts the link, waits, restores it, then writes a line
    t0 = time.monotonic()
    back = sv.bridge.wait_for(lambda: (r := sv.bridge.robot(rid)).state_received is not None
                              and time.time() - r.state_received < 0.3, 30)
    say(back=back, reconnect_s=round(time.monotonic() - t0, 2), control=sv.control.status(rid))
    gate.wait(1.0)  # the robot must stay stopped now, until the operator says go
    say(go_again=True)
    ws.send(json.dumps({"type": "intent", "intent": "go", "cid": 2}))
    moving = sv.bridge.wait_for(lambda: (st := sv.bridge.robot(rid).state) is not None
                                and st.stop_reason is None and st.applied["linear"] > 0, 10)
    before = sv.recorder.status(rid)["frames"]
    while sv.recorder.status(rid)["frames"] < before + 15:
        gate.wait(0.05)
    row = httpx.post(f"{url}/api/recording/{rid}/stop", timeout=30).json()
    stop.set()
    ws.close()
    events = [json.loads(ros.data) for _, _, ros in decoded(Path(sys.argv[1]) / row["path"], topics=["/steerlab/events"])]
    say(done=True, moving_again=moving, row=row, events=events)
'''

AGENT_DRIVER = r'''
import json, sys, threading, time
from robot_agent.agent import Agent, AgentConfig
from robot_agent.sim import build_sim
from robot_agent.zenoh_config import connector

cam, drive, world = build_sim("empty_room", seed=0)
agent = Agent(AgentConfig(robot_id="net1", rate_hz=30, cmd_timeout=0.3), cam, drive, connector(sys.argv[1]), world=world)
agent.start()
last = object()
gate = threading.Event()
try:
    while not gate.wait(0.005):
        reason = agent._stop_reason
        if reason != last:
            last = reason
            print(json.dumps({"t": time.time(), "stop_reason": reason}), flush=True)
        if sys.stdin.closed:
            break
finally:
    agent.stop()
'''


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True)


@pytest.fixture
def netns(skip_or_fail: Callable[[str], NoReturn]) -> Iterator[dict[str, str]]:
    """Two namespaces joined by a veth pair; removed afterwards (which removes the veths)."""
    tag = secrets.token_hex(3)
    srv, agt = f"stl-srv-{tag}", f"stl-agt-{tag}"
    r = _ip("netns", "add", srv)
    if r.returncode != 0:
        skip_or_fail(f"network namespaces not permitted here: {r.stderr.strip()}")
    try:
        steps = [("netns", "add", agt),
                 ("link", "add", f"vs{tag}", "type", "veth", "peer", "name", f"va{tag}"),
                 ("link", "set", f"vs{tag}", "netns", srv), ("link", "set", f"va{tag}", "netns", agt),
                 ("-n", srv, "addr", "add", f"{SERVER_IP}/24", "dev", f"vs{tag}"),
                 ("-n", agt, "addr", "add", f"{AGENT_IP}/24", "dev", f"va{tag}"),
                 ("-n", srv, "link", "set", "lo", "up"), ("-n", agt, "link", "set", "lo", "up"),
                 ("-n", srv, "link", "set", f"vs{tag}", "up"), ("-n", agt, "link", "set", f"va{tag}", "up")]
        for step in steps:
            r = _ip(*step)
            if r.returncode != 0:
                skip_or_fail(f"cannot set up the veth pair ({' '.join(step)}): {r.stderr.strip()}")
        yield {"srv": srv, "agt": agt, "agent_link": f"va{tag}"}
    finally:
        for ns in (srv, agt):
            _ip("netns", "del", ns)


def _lines(proc: subprocess.Popen, out: list[dict[str, Any]], cv: threading.Condition) -> None:
    assert proc.stdout is not None
    for line in proc.stdout:
        try:
            msg = json.loads(line)
        except json.JSONDecodeError:
            continue
        with cv:
            out.append(msg)
            cv.notify_all()


def _spawn(ns: str, code: str, *args: str) -> tuple[subprocess.Popen, list[dict[str, Any]], threading.Condition]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-c", code, *args], cwd=ROOT, env=env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    out: list[dict[str, Any]] = []
    cv = threading.Condition()
    threading.Thread(target=_lines, args=(proc, out, cv), daemon=True).start()
    return proc, out, cv


def _await(out: list[dict[str, Any]], cv: threading.Condition, key: str, timeout: float) -> dict[str, Any]:
    with cv:
        assert cv.wait_for(lambda: any(key in m or "error" in m for m in out), timeout), f"no {key!r} in {out}"
        msg = next(m for m in out if key in m or "error" in m)
    assert "error" not in msg, msg
    return msg


def test_network_cut_for_5_s_stops_the_robot_and_the_recording_survives(netns: dict[str, str], tmp_path: Path) -> None:
    endpoint = f"tcp/{SERVER_IP}:7447"
    server, s_out, s_cv = _spawn(netns["srv"], SERVER_DRIVER, str(tmp_path / "data"), endpoint)
    agent, a_out, a_cv = _spawn(netns["agt"], AGENT_DRIVER, endpoint)
    try:
        _await(s_out, s_cv, "ready", 90)
        r = _ip("-n", netns["agt"], "link", "set", netns["agent_link"], "down")
        cut_t = time.time()
        assert r.returncode == 0, r.stderr
        threading.Event().wait(CUT_S)  # the fault itself lasts 5 s
        r = _ip("-n", netns["agt"], "link", "set", netns["agent_link"], "up")
        restored_t = time.time()
        assert r.returncode == 0, r.stderr
        assert server.stdin is not None
        server.stdin.write("restored\n")
        server.stdin.flush()
        back = _await(s_out, s_cv, "back", 40)
        go_again = _await(s_out, s_cv, "go_again", 40)
        done = _await(s_out, s_cv, "done", 60)
    finally:
        for p in (server, agent):
            if p.stdin is not None:
                p.stdin.close()
            p.terminate()
        for p in (server, agent):
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
    # The robot stopped by itself within cmd_timeout of the cut...
    with a_cv:
        transitions = list(a_out)
    after_cut = [m for m in transitions if m["t"] > cut_t]
    assert after_cut and after_cut[0]["stop_reason"] == "cmd_timeout", transitions
    assert after_cut[0]["t"] - cut_t <= 0.3 + 0.15, after_cut[0]["t"] - cut_t
    # ...and did not drive again until the operator said go after the link came back.
    moving = [m for m in after_cut if m["stop_reason"] is None]
    assert moving and moving[0]["t"] >= go_again["t"], (moving[:1], go_again, restored_t)
    assert back["back"] and back["control"]["stop_reason"] == "robot_lost", back
    assert done["moving_again"], done
    # Reconnected, and the same session recorded through it, with the loss marked.
    row, events = done["row"], done["events"]
    assert row["status"] == "complete" and row["id"] == _await(s_out, s_cv, "ready", 1)["session_id"]
    kinds = [e["type"] for e in events]
    lost = next(e for e in events if e["type"] == "robot_lost")
    assert lost["reason"] == "state_timeout", events
    assert "robot_back" in kinds and kinds.index("robot_back") > kinds.index("robot_lost"), kinds
    gaps = [e for e in events if e["type"] == "gap"]
    assert sum(g["lost"] for g in gaps) >= 30 * (CUT_S - 2), gaps  # ~150 frames never arrived
    assert row["lost_gap"] >= 30 * (CUT_S - 2), row
    print(json.dumps({"reconnect_s_after_restore": back["reconnect_s"], "stopped_after_cut_s":
                      round(after_cut[0]["t"] - cut_t, 3), "lost_gap": row["lost_gap"], "frames": row["frames"]}))
