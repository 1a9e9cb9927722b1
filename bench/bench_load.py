"""Load: live viewers on the stream while an operator drives and a recording runs.

``steerlab serve`` (login on: every client sends its token), the real agent on the MuJoCo sim
(``empty_room``, 30 Hz, real time) and the viewers each run in their own process over
loopback TCP Zenoh with shared memory off. Two phases in the same run, the baseline first:
0 viewers, then ``--viewers`` (default 10). In each, an operator sends ``--intents`` steering
intents on the control WebSocket (~20 per second, pinging like the browser) while a recording
runs; then the recording is stopped and checked.

Figures per phase:

- ``control_ms``: intent sent on the WebSocket -> the agent applies that command (its
  ``on_applied`` callback), p50/p90/p99/max, and intents never applied;
- ``viewer_fps``: frames each viewer received (newest-frame-only: a slow viewer skips frames
  by design, ``viewer_skipped`` counts the seqs it never saw);
- ``recording``: frames in the file, the recorder's ``lost_gap``/``lost_overflow``, the agent's
  missed camera ticks, and ``lost_in_transport`` counted exactly from the States in the file
  (see ``bench/soak.py``).

Prints one JSON object.

    python bench/bench_load.py [--viewers 10] [--intents 300]
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_control import _agent_child, _viewers_child, summary  # noqa: E402  the same robot and viewers as the control benchmark
from soak import exact_loss, frames_in_file  # noqa: E402


class Load:
    """Server, agent and (per phase) viewers in their own processes."""

    def __enter__(self) -> "Load":
        import multiprocessing as mp

        import httpx

        from robot_agent.zenoh_config import free_tcp_endpoint
        from server.cli.serve import free_port

        self.tmp = tempfile.TemporaryDirectory(prefix="steerlab-load-")
        self.token = f"stl_bench_{secrets.token_urlsafe(16)}"
        ep, port = free_tcp_endpoint(), free_port()
        self.url = f"http://127.0.0.1:{port}"
        self.http = httpx.Client(base_url=self.url, headers={"Authorization": f"Bearer {self.token}"}, timeout=30)
        self.server = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "serve", "--data-dir", self.tmp.name, "--port", str(port), "--listen", ep,
             "--log-level", "warning"], cwd=ROOT, env={**os.environ, "STEERLAB_TOKEN": self.token},
            stdout=subprocess.DEVNULL, stderr=sys.stderr)
        self.ctx = mp.get_context("spawn")
        self.stop = self.ctx.Event()
        self._conn, child = self.ctx.Pipe(duplex=False)
        self.applied: dict[int, int] = {}
        self.stamped: dict[int, int] = {}  # seq -> the server's stamp when it published the command
        self.cv = threading.Condition()
        self.driving = threading.Event()  # set while the operator's control socket is open
        self._wait(lambda: self._get("/api/health") is not None, 60, "server")
        self.agent = self.ctx.Process(target=_agent_child, args=(ep, "empty_room", child, self.stop))
        self.agent.start()
        threading.Thread(target=self._pump, daemon=True).start()
        self._wait(lambda: any(r["alive"] and r["state"] for r in (self._get("/api/robots") or [])), 60, "agent")
        return self

    def _get(self, path: str) -> Any:
        import httpx

        try:
            r = self.http.get(path)
            return r.json() if r.status_code == 200 else None
        except httpx.HTTPError:
            return None

    def _wait(self, pred: Any, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > deadline or self.server.poll() is not None:
                raise RuntimeError(f"{what} did not come up")
            self.stop.wait(0.1)

    def _pump(self) -> None:
        while True:
            try:
                seq, t = self._conn.recv()
            except (EOFError, OSError):
                return
            if seq == "fps":
                return
            with self.cv:
                self.applied[seq], self.stamped[seq] = t[0], t[1]
                self.cv.notify_all()

    def phase(self, viewers: int, intents: int) -> dict[str, Any]:
        stop = self.ctx.Event()
        counts, skipped = self.ctx.Array("i", max(1, viewers)), self.ctx.Array("i", max(1, viewers))
        proc = None
        if viewers:
            live = self.url.replace("http://", "ws://") + "/ws/live/sim1"
            proc = self.ctx.Process(target=_viewers_child, args=(live, viewers, counts, stop, skipped, self.token))
            proc.start()
            self._wait(lambda: all(c > 0 for c in counts[:viewers]), 30, "viewers")
        self.http.post("/api/recording/sim1/start", json={"operator": "bench"}).raise_for_status()
        t0 = time.monotonic()
        c0 = list(counts)
        lat, split = self._drive(intents)
        elapsed = time.monotonic() - t0
        frames = [c - b for c, b in zip(counts, c0)][:viewers]
        row = self.http.post("/api/recording/sim1/stop").json()
        stop.set()
        if proc is not None:
            proc.join(10)
        path = Path(self.tmp.name) / row["path"]
        exact = exact_loss(path)
        return {
            "viewers": viewers,
            "control_ms": summary(lat, intents),
            "control_split_ms": {k: summary(v, intents) for k, v in split.items()},
            "viewer_fps": [round(f / elapsed, 1) for f in frames],
            "viewer_skipped": list(skipped)[:viewers],
            "recording": {"frames": row["frames"], "frames_in_file": frames_in_file(path), "lost_gap": row["lost_gap"],
                          "lost_overflow": row["lost_overflow"], "lost_bad": row["lost_bad"],
                          "lost_in_transport": exact["lost_in_transport"]},
            "seconds": round(elapsed, 1),
        }

    def _drive(self, n: int) -> tuple[list[float], dict[str, list[float]]]:
        """Send ``n`` intents; return the latencies (sent -> applied, ms) and their split at
        the server's publish stamp: ``ws_to_publish`` (socket, event loop, control hub) and
        ``publish_to_applied`` (Zenoh and the agent)."""
        from websockets.sync.client import connect

        url = self.url.replace("http://", "ws://") + "/ws/control/sim1?name=bench"
        sent_seq: dict[int, int] = {}
        cv = threading.Condition()
        lat: list[float] = []
        split: dict[str, list[float]] = {"ws_to_publish": [], "publish_to_applied": []}
        with connect(url, additional_headers={"Authorization": f"Bearer {self.token}"}) as ws:
            self.driving.set()

            def reader() -> None:
                try:
                    for raw in ws:
                        m = json.loads(raw)
                        if m["type"] == "sent":
                            with cv:
                                sent_seq[m["cid"]] = m["seq"]
                                cv.notify_all()
                except Exception:  # noqa: BLE001 - closed
                    pass

            threading.Thread(target=reader, daemon=True).start()
            ws.send(json.dumps({"type": "intent", "intent": "go", "cid": 0}))
            for cid in range(1, n + 1):
                t_send = time.time_ns()
                ws.send(json.dumps({"type": "intent", "intent": "level", "level": (cid % 7) - 3, "cid": cid}))
                with cv:
                    cv.wait_for(lambda cid=cid: cid in sent_seq, 2)
                seq = sent_seq.get(cid)
                with self.cv:
                    self.cv.wait_for(lambda seq=seq: seq in self.applied, 2)
                    t_applied = self.applied.get(seq) if seq is not None else None
                    t_pub = self.stamped.get(seq) if seq is not None else None
                if t_applied is not None and t_pub is not None:
                    lat.append((t_applied - t_send) / 1e6)
                    split["ws_to_publish"].append((t_pub - t_send) / 1e6)
                    split["publish_to_applied"].append((t_applied - t_pub) / 1e6)
                ws.send(json.dumps({"type": "ping"}))
                self.stop.wait(0.05)
            ws.send(json.dumps({"type": "intent", "intent": "stop"}))
            self.driving.clear()
        return lat, split

    def __exit__(self, *exc: Any) -> None:
        self.stop.set()
        self.agent.join(20)
        self.server.send_signal(signal.SIGINT)
        try:
            self.server.wait(30)
        except subprocess.TimeoutExpired:
            self.server.kill()
        self.http.close()
        self.tmp.cleanup()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--viewers", type=int, default=10)
    ap.add_argument("--intents", type=int, default=300)
    a = ap.parse_args()
    with Load() as load:
        baseline = load.phase(0, a.intents)
        loaded = load.phase(a.viewers, a.intents)
    print(json.dumps({"benchmark": "load", "baseline": baseline, "loaded": loaded, "auth": True,
                      "goal_control_p99_ms": 20, "cpus": os.cpu_count()}))


if __name__ == "__main__":
    main()
