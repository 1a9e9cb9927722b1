"""Control latency through the server: operator intent -> command applied on the agent.

Runs ``steerlab serve`` and the real agent on the MuJoCo sim (``empty_room``, 30 Hz, real
time) in separate processes, joined over loopback TCP Zenoh with shared memory off, while 3
live viewers (a third process, acking each frame like the browser) watch and a recording runs.

- ``ws_to_applied_ms``: a Python client sends an intent on the control WebSocket; measured
  from just before ``send`` to the agent's ``on_applied`` callback for that command's seq.
- ``key_to_applied_ms``: the same from a key event in headless Chromium on the Drive page
  (``KeyboardEvent.timeStamp``) to the agent applying it.
- ``ws_to_ack_ms``: the round trip the UI shows: intent sent -> the server sees that seq
  applied in a frameset or State -> ack back on the socket.

Goal: p99 < 20 ms. Prints one JSON object.

    python bench/bench_control.py [--intents 300] [--keys 100]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robot_agent.hardware.base import Camera, CameraFrame  # noqa: E402


def pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 3) if values else None


def summary(values: list[float], expected: int) -> dict[str, Any]:
    return {"p50": pct(values, 50), "p90": pct(values, 90), "p99": pct(values, 99),
            "max": round(max(values), 3) if values else None, "n": len(values), "missing": expected - len(values)}


class WallClockCamera(Camera):
    """Wraps the sim camera and stamps each frame with the wall clock just before rendering.

    The sim's own stamp is world start + sim time, which falls behind the wall clock whenever
    the loop misses a tick; glass-to-glass needs the true moment of capture.
    """

    def __init__(self, inner: Camera) -> None:
        self.inner = inner

    @property
    def intrinsics(self) -> Any:
        return self.inner.intrinsics

    def start(self) -> None:
        self.inner.start()

    def capture(self) -> CameraFrame:
        t = time.time_ns()
        frame = self.inner.capture()
        frame.capture_ns = t  # CameraFrame is a plain class (its images may be deferred)
        return frame

    def capture_deferred(self) -> CameraFrame:
        t = time.time_ns()
        frame = self.inner.capture_deferred()
        frame.capture_ns = t
        return frame

    def close(self) -> None:
        self.inner.close()


def _agent_child(endpoint: str, world: str, conn: Any, stop: Any) -> None:
    """The robot: the real agent on the sim, in its own process; reports (seq, applied_ns)."""
    from robot_agent.agent import Agent, AgentConfig
    from robot_agent.sim import build_sim
    from robot_agent.zenoh_config import connector

    cam, drive, w = build_sim(world, 0, realtime=True, camera_hz=30.0)
    lock = threading.Lock()

    def on_applied(cmd: Any, t_ns: int) -> None:
        with lock:
            conn.send((cmd.seq, (t_ns, cmd.stamp_ns)))

    agent = Agent(AgentConfig(robot_id="sim1", rate_hz=30.0), WallClockCamera(cam), drive,
                  connector(endpoint), world=w, on_applied=on_applied)
    agent.start()
    stop.wait()
    agent.stop()
    conn.send(("fps", agent.counters.fps))


def _viewers_child(url: str, n: int, counts: Any, stop: Any, skipped: Any = None, token: str | None = None) -> None:
    """``n`` live viewers in their own process, acknowledging every frame like the browser.

    ``counts[i]`` counts viewer i's frames; ``skipped[i]`` (optional) the seqs it never saw
    (newest-frame-only: a busy viewer skips by design); ``token`` signs in with a Bearer token.
    """
    from websockets.sync.client import connect

    from server.link.live import unpack_frame

    headers = {"Authorization": f"Bearer {token}"} if token else None

    def run(i: int) -> None:
        last = None
        with connect(url, max_size=None, additional_headers=headers) as ws:
            while not stop.is_set():
                try:
                    header = unpack_frame(ws.recv(timeout=1))[0]
                except TimeoutError:
                    continue
                counts[i] += 1
                if skipped is not None and last is not None and header["seq"] > last + 1:
                    skipped[i] += header["seq"] - last - 1
                last = header["seq"]
                ws.send(json.dumps({"ack": header["seq"]}))

    threads = [threading.Thread(target=run, args=(i,), daemon=True) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


class Rig:
    """``steerlab serve``, the sim agent and the viewers, each in its own process, as on a
    real deployment (browser, server and robot never share an interpreter)."""

    def __init__(self, viewers: int = 3, record: bool = True, world: str = "empty_room") -> None:
        self.n_viewers, self.record, self.world = viewers, record, world
        self.applied: dict[int, int] = {}
        self.stamped: dict[int, int] = {}  # seq -> the server's send stamp (Command.stamp_ns)
        self.applied_cv = threading.Condition()
        self.agent_fps: float | None = None

    def _pump(self) -> None:
        while True:
            try:
                seq, t = self._conn.recv()
            except (EOFError, OSError):
                return
            if seq == "fps":
                self.agent_fps = t
                return
            with self.applied_cv:
                self.applied[seq], self.stamped[seq] = t
                self.applied_cv.notify_all()

    def __enter__(self) -> "Rig":
        import multiprocessing as mp
        import subprocess

        import httpx

        from robot_agent.zenoh_config import free_tcp_endpoint
        from server.cli.serve import free_port

        self.tmp = tempfile.TemporaryDirectory(prefix="steerlab-bench-")
        ep, port = free_tcp_endpoint(), free_port()
        self.url = f"http://127.0.0.1:{port}"
        root = Path(__file__).resolve().parents[1]
        self.server = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "serve", "--data-dir", self.tmp.name, "--port", str(port),
             # --no-auth: this measures the control path; bench_load.py measures with login on.
             "--listen", ep, "--log-level", "warning", "--no-auth"], cwd=root)
        ctx = mp.get_context("spawn")
        self.stop = ctx.Event()
        self._conn, child = ctx.Pipe(duplex=False)
        deadline = time.monotonic() + 30
        while True:  # the server's own readiness signal is its health endpoint
            try:
                if httpx.get(f"{self.url}/api/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or self.server.poll() is not None:
                raise RuntimeError("server did not come up")
            self.stop.wait(0.1)
        self.agent = ctx.Process(target=_agent_child, args=(ep, self.world, child, self.stop))
        self.agent.start()
        threading.Thread(target=self._pump, daemon=True).start()
        while not any(r["alive"] and r["state"] for r in httpx.get(f"{self.url}/api/robots").json()):
            if time.monotonic() > deadline + 30 or not self.agent.is_alive():
                raise RuntimeError("agent never reported state")
            self.stop.wait(0.1)
        self.counts = ctx.Array("i", self.n_viewers)
        live = self.url.replace("http://", "ws://") + "/ws/live/sim1"
        self.viewers = ctx.Process(target=_viewers_child, args=(live, self.n_viewers, self.counts, self.stop))
        self.viewers.start()
        if self.record:
            httpx.post(f"{self.url}/api/recording/sim1/start", json={"operator": "bench"}, timeout=10).raise_for_status()
        return self

    def wait_applied(self, seq: int, timeout: float = 2.0) -> int | None:
        with self.applied_cv:
            self.applied_cv.wait_for(lambda: seq in self.applied, timeout)
            return self.applied.get(seq)

    def state(self) -> Any:
        import httpx

        return httpx.get(f"{self.url}/api/robots/sim1", timeout=5).json()["state"]

    def __exit__(self, *exc: Any) -> None:
        import signal

        import httpx

        self.rec_summary = None
        if self.record:
            r = httpx.post(f"{self.url}/api/recording/sim1/stop", timeout=30)
            self.rec_summary = r.json() if r.status_code == 200 else None
        self.stop.set()
        self.viewers.join(10)
        self.agent.join(20)
        self.server.send_signal(signal.SIGINT)
        self.server.wait(30)
        self.tmp.cleanup()


def bench_ws(rig: Rig, n: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """Intents from a Python WebSocket client at ~20 per second."""
    from websockets.sync.client import connect

    url = rig.url.replace("http://", "ws://") + "/ws/control/sim1?name=bench"
    lat, acks, to_server, zenoh = [], [], [], []
    sent_at: dict[int, int] = {}
    sent_seq: dict[int, int] = {}
    ack_cv = threading.Condition()
    ack_rtt: dict[int, float] = {}
    with connect(url) as ws:
        def reader() -> None:
            try:
                for raw in ws:
                    m = json.loads(raw)
                    with ack_cv:
                        if m["type"] == "sent":
                            sent_seq[m["cid"]] = m["seq"]
                        elif m["type"] == "ack" and m.get("cid") in sent_at:
                            ack_rtt[m["cid"]] = (time.time_ns() - sent_at[m["cid"]]) / 1e6
                        ack_cv.notify_all()
            except Exception:  # noqa: BLE001 - closed
                pass

        threading.Thread(target=reader, daemon=True).start()
        ws.send(json.dumps({"type": "intent", "intent": "go", "cid": 0}))
        for cid in range(1, n + 1):
            level = (cid % 7) - 3
            sent_at[cid] = time.time_ns()
            ws.send(json.dumps({"type": "intent", "intent": "level", "level": level, "cid": cid}))
            with ack_cv:
                ack_cv.wait_for(lambda cid=cid: cid in sent_seq, 2)
            seq = sent_seq.get(cid)
            t_applied = rig.wait_applied(seq) if seq is not None else None
            if t_applied is None:
                print(f"intent {cid} (seq {seq}) was not applied", file=sys.stderr)
            else:
                lat.append((t_applied - sent_at[cid]) / 1e6)
                to_server.append((rig.stamped[seq] - sent_at[cid]) / 1e6)
                zenoh.append((t_applied - rig.stamped[seq]) / 1e6)
            ws.send(json.dumps({"type": "ping"}))
            with ack_cv:
                ack_cv.wait_for(lambda cid=cid: cid in ack_rtt, 0.05)
        with ack_cv:
            ack_cv.wait_for(lambda: len(ack_rtt) >= n, 2)
        acks = [ack_rtt[c] for c in sorted(ack_rtt)]
        ws.send(json.dumps({"type": "intent", "intent": "stop"}))
    out = summary(lat, n)
    out["split"] = {"ws_to_server_publish": summary(to_server, n), "publish_to_applied": summary(zenoh, n)}
    return out, summary(acks, n)


def bench_keys(rig: Rig, n: int) -> dict[str, Any]:
    """Key presses in headless Chromium on the Drive page."""
    from playwright.sync_api import sync_playwright

    args = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
            "--disable-sync", "--no-first-run"]
    lat: list[float] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=args)
        try:
            page = browser.new_page()
            page.goto(f"{rig.url}/#/drive?robot=sim1")
            page.wait_for_selector("#role[data-state]", timeout=15000)
            if page.locator("#role").get_attribute("data-state") != "operator":
                page.click("#takeover")
            page.wait_for_selector('#role[data-state="operator"]', timeout=5000)
            page.keyboard.press("ArrowUp")
            for i in range(n):
                page.keyboard.press("ArrowLeft" if (i // 3) % 2 == 0 else "ArrowRight")
                page.wait_for_timeout(50)
            page.wait_for_timeout(500)
            intents = page.evaluate("window.__steerlabIntents || []")
        finally:
            browser.close()
    for it in intents[1:]:
        if it.get("seq") is None:
            continue
        t = rig.wait_applied(it["seq"], 0.5)  # noqa: SIM108
        if t is not None:
            lat.append(t / 1e6 - it["t0"])
    return summary(lat, n)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--intents", type=int, default=300)
    ap.add_argument("--keys", type=int, default=100)
    ap.add_argument("--viewers", type=int, default=3)
    ap.add_argument("--no-record", action="store_true")
    a = ap.parse_args()
    with Rig(viewers=a.viewers, record=not a.no_record) as rig:
        t0 = time.monotonic()
        ws, ack = bench_ws(rig, a.intents)
        keys = bench_keys(rig, a.keys) if a.keys else None
        elapsed = time.monotonic() - t0
        frames = list(rig.counts)
        state = rig.state()
    out = {
        "benchmark": "control",
        "ws_to_applied_ms": ws,
        "key_to_applied_ms": keys,
        "ws_to_ack_ms": ack,
        "viewers": a.viewers,
        "viewer_fps": [round(f / elapsed, 1) for f in frames],
        "agent_fps": state["fps"] if state else None,
        "recording": None if rig.rec_summary is None else
        {k: rig.rec_summary.get(k) for k in ("frames", "bytes", "lost_gap", "lost_overflow")},
        "goal_p99_ms": 20,
        "cpus": os.cpu_count(),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
