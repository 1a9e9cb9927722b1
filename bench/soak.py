"""Soak: the server and the sim agent at 30 fps for N minutes, recording, driven and watched.

Runs the server (the real app under uvicorn) and the real agent on the MuJoCo sim
(``empty_room``, 30 Hz, real time) as two child processes over loopback TCP Zenoh, with an
operator on the control WebSocket (pings at 10 Hz, a steering change every 5 s), one live
viewer acknowledging every frame like the browser, and a recording that is rotated every
``--rotate-minutes`` (stop, check the file, start the next one; the checked file is deleted
so an hour at ~2 MB/s does not fill the disk).

Every minute it samples the RSS of the server and agent processes (``/proc/<pid>/status``)
and the agent's counters. At the end it prints one JSON object: RSS series and their growth
(first full minute -> last, and a least-squares slope in MB/hour over the minutes after
warm-up), and frame accounting per session: frames in the file (MCAP summary counts of
``/steerlab/frame``), the recorder's ``lost_gap``/``lost_overflow``/``lost_bad``, and the
agent's missed camera ticks over the same span (a missed tick skips a seq, so the recorder
counts it as a gap although no published frame was lost; ``lost_in_transport`` is the gap
minus those, counted exactly from the States recorded in the same file, see :func:`exact_loss`).

Bounded: it stops by itself after ``--minutes`` (plus shutdown), loopback only.

    nohup python bench/soak.py --minutes 60 > /tmp/soak.json 2> /tmp/soak.log &
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
ROBOT = "soak1"


def rss_mb(pid: int) -> float | None:
    """Resident set size of ``pid`` in MiB, or None if it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024, 2)
    except OSError:
        return None
    return None


def slope_mb_per_h(samples: list[tuple[float, float]]) -> float | None:
    """Least-squares slope of (minute, MiB) samples, in MiB per hour."""
    if len(samples) < 3:
        return None
    n = len(samples)
    mx = sum(t for t, _ in samples) / n
    my = sum(v for _, v in samples) / n
    den = sum((t - mx) ** 2 for t, _ in samples)
    if den == 0:
        return None
    return round(60 * sum((t - mx) * (v - my) for t, v in samples) / den, 2)


FLAT_SLOPE_MB_PER_H = 5.0
FLAT_SPREAD_MB = 10.0


def memory_flat(rss: dict[str, Any]) -> bool | None:
    """The soak's verdict on one process: after warm-up, a least-squares slope within
    ±:data:`FLAT_SLOPE_MB_PER_H` and no sample more than :data:`FLAT_SPREAD_MB` above the first
    (a week at 5 MB/h would be under 1 GB, and a leak of one session's worth shows as a step)."""
    if rss["slope_mb_per_h"] is None:
        return None
    return abs(rss["slope_mb_per_h"]) <= FLAT_SLOPE_MB_PER_H and rss["max_mb"] - rss["first_mb"] <= FLAT_SPREAD_MB


def frames_in_file(path: Path) -> int:
    """Messages on ``/steerlab/frame`` according to the MCAP summary (one per recorded frame)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None, f"{path} has no summary"
    ids = [cid for cid, ch in summary.channels.items() if ch.topic == "/steerlab/frame"]
    return sum(summary.statistics.channel_message_counts.get(cid, 0) for cid in ids)


def exact_loss(path: Path) -> dict[str, int]:
    """Frames the agent published but the file lacks, counted exactly from the file itself.

    The agent builds each State on its loop thread right after publishing that tick's frame,
    so a State with ``frames_sent = S`` and ``frames_dropped = D`` says: S frames were
    published so far, the last with seq ``S + D``. Between the first and the last State in the
    file, ``S2 - S1`` frames were published with seqs in ``(S1 + D1, S2 + D2]``; every one of
    them should be in the file.
    """
    from server.recording.summary import decoded

    states: list[tuple[int, int, int]] = []
    seqs: list[int] = []
    first_capture, last_capture = 2**63, 0
    for channel, _msg, ros in decoded(path, topics=["/steerlab/frame", "/steerlab/state"]):
        if channel.topic == "/steerlab/frame":
            seqs.append(int(ros.frame_seq))
            first_capture = min(first_capture, int(ros.capture_ns))
            last_capture = max(last_capture, int(ros.capture_ns))
        else:
            st = json.loads(ros.data)
            states.append((int(st["stamp_ns"]), int(st["frames_sent"]), int(st["frames_dropped"])))
    # States and frames travel separately (other priorities, other Zenoh threads), so near the
    # start and the stop of a recording one may be in the file without the other: count only
    # between States at least 0.5 s inside the span of the recorded frames.
    states = [s for s in states if first_capture + 500_000_000 <= s[0] <= last_capture - 500_000_000]
    if len(states) < 2:
        return {"published_between_states": 0, "recorded_between_states": 0, "lost_in_transport": 0}
    (t1, s1, d1), (_, s2, d2) = states[0], states[-1]
    lo, hi = s1 + d1, s2 + d2
    have = {q for q in seqs if lo < q <= hi}
    where = []  # (seconds into the session, frames lost) between consecutive States
    for (ta, sa, da), (_, sb, db) in zip(states, states[1:]):
        lost = (sb - sa) - sum(1 for q in range(sa + da + 1, sb + db + 1) if q in have)
        if lost:
            where.append((round((ta - t1) / 1e9, 1), lost))
    return {"published_between_states": s2 - s1, "recorded_between_states": len(have),
            "lost_in_transport": (s2 - s1) - len(have), "loss_at_s": where[:20]}


def child_server(data_dir: str, port: int, endpoint: str) -> None:
    """The server process: the real app with auth off (this measures memory and frames; the
    access tests are in tests/test_auth.py)."""
    import logging

    from robot_agent.zenoh_config import listener
    from server.app import create_app
    from server.cli.serve import _uvicorn_server
    from server.settings import Settings

    logging.basicConfig(level="WARNING")
    settings = Settings(data_dir=Path(data_dir), host="127.0.0.1", port=port, zenoh=listener(endpoint), auth=False)
    _uvicorn_server(create_app(settings), settings, "warning").run()


class Soak:
    """The two child processes, the clients, and the bookkeeping."""

    def __init__(self, minutes: float, rotate_minutes: float, sample_s: float) -> None:
        self.minutes, self.rotate_s, self.sample_s = minutes, rotate_minutes * 60, sample_s
        self.samples: list[dict[str, Any]] = []
        self.sessions: list[dict[str, Any]] = []
        self.viewer_frames = 0
        self.pongs: list[float] = []
        self.errors: list[str] = []

    async def run(self) -> dict[str, Any]:
        import httpx

        from robot_agent.zenoh_config import free_tcp_endpoint
        from server.cli.serve import free_port

        tmp = tempfile.TemporaryDirectory(prefix="steerlab-soak-")
        ep, port = free_tcp_endpoint(), free_port()
        self.url = f"http://127.0.0.1:{port}"
        self.data = Path(tmp.name)
        self.server = subprocess.Popen([sys.executable, __file__, "--child-server", tmp.name, str(port), ep], cwd=ROOT,
                                       stdout=sys.stderr)
        self.agent = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "agent", "--sim", "--world", "empty_room", "--robot-id", ROBOT,
             "--rate", "30", "--connect", ep, "--log-level", "WARNING"], cwd=ROOT, stdout=sys.stderr)
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"))
        try:
            async with httpx.AsyncClient(base_url=self.url, timeout=30) as http:
                self.http = http
                await self._wait_ready()
                t0 = time.monotonic()
                end = t0 + self.minutes * 60
                tasks = [asyncio.create_task(self._operator(end)), asyncio.create_task(self._viewer(end))]
                await self._record_and_sample(t0, end)
                await asyncio.gather(*tasks, return_exceptions=True)
                elapsed = time.monotonic() - t0
        finally:
            for p in (self.agent, self.server):
                if p.poll() is None:
                    p.send_signal(signal.SIGINT)
            for p in (self.agent, self.server):
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()
            tmp.cleanup()
            self.pool.shutdown()
        return self._report(elapsed)

    async def _wait_ready(self) -> None:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                robots = (await self.http.get("/api/robots")).json()
                if any(r["robot_id"] == ROBOT and r["alive"] and r["state"] for r in robots):
                    return
            except Exception:  # noqa: BLE001 - not up yet
                pass
            if self.server.poll() is not None or self.agent.poll() is not None:
                raise RuntimeError("a child process died during start")
            await asyncio.sleep(0.2)
        raise RuntimeError("server or agent did not come up in 90 s")

    async def _state(self) -> dict[str, Any]:
        return (await self.http.get(f"/api/robots/{ROBOT}")).json()["state"] or {}

    async def _start_session(self) -> dict[str, Any]:
        st = await self._state()
        r = await self.http.post(f"/api/recording/{ROBOT}/start", json={"operator": "soak"})
        r.raise_for_status()
        return {"session_id": r.json()["session_id"], "agent_dropped_start": st.get("frames_dropped")}

    async def _stop_session(self, sess: dict[str, Any]) -> None:
        r = await self.http.post(f"/api/recording/{ROBOT}/stop")
        st = await self._state()
        row = r.json()
        path = self.data / row["path"]
        # In another process: decoding a 10-minute file in a thread would hold the GIL long
        # enough to starve the operator's pings (and the server would stop the robot).
        loop = asyncio.get_running_loop()
        in_file = await loop.run_in_executor(self.pool, frames_in_file, path)
        exact = await loop.run_in_executor(self.pool, exact_loss, path)
        missed = (st.get("frames_dropped") or 0) - (sess["agent_dropped_start"] or 0)
        sess.update(status=row["status"], frames=row["frames"], frames_in_file=in_file, lost_gap=row["lost_gap"],
                    lost_overflow=row["lost_overflow"], lost_bad=row["lost_bad"], agent_missed_ticks=missed,
                    duration_s=row["duration_s"], mb=round(row["bytes"] / 2**20, 1), **exact)
        self.sessions.append(sess)
        path.unlink(missing_ok=True)

    async def _record_and_sample(self, t0: float, end: float) -> None:
        sess = await self._start_session()
        rotate_at = t0 + self.rotate_s
        next_sample = t0
        while True:
            now = time.monotonic()
            if now >= next_sample:
                st = await self._state()
                self.samples.append({"minute": round((now - t0) / 60, 2), "server_rss_mb": rss_mb(self.server.pid),
                                     "agent_rss_mb": rss_mb(self.agent.pid), "agent_fps": st.get("fps"),
                                     "frames_sent": st.get("frames_sent"), "frames_dropped": st.get("frames_dropped"),
                                     "viewer_frames": self.viewer_frames})
                print(json.dumps(self.samples[-1]), file=sys.stderr, flush=True)
                next_sample += self.sample_s
            if now >= end:
                break
            if now >= rotate_at:
                await self._stop_session(sess)
                sess = await self._start_session()
                rotate_at += self.rotate_s
            await asyncio.sleep(max(0.05, min(next_sample, rotate_at, end) - time.monotonic()))
            if self.server.poll() is not None or self.agent.poll() is not None:
                self.errors.append("a child process died")
                return
        await self._stop_session(sess)

    async def _operator(self, end: float) -> None:
        import websockets

        url = self.url.replace("http://", "ws://") + f"/ws/control/{ROBOT}?name=soak"
        try:
            async with websockets.connect(url) as ws:
                async def reader() -> None:
                    async for raw in ws:
                        m = json.loads(raw)
                        if m.get("type") == "pong" and isinstance(m.get("t"), (int, float)):
                            self.pongs.append(time.monotonic() * 1000 - m["t"])

                rd = asyncio.create_task(reader())
                await ws.send(json.dumps({"type": "intent", "intent": "go", "cid": 0}))
                i = 0
                while time.monotonic() < end:
                    await ws.send(json.dumps({"type": "ping", "t": time.monotonic() * 1000}))
                    i += 1
                    if i % 50 == 0:  # every 5 s: a new steering level, and go (in case anything stopped it)
                        await ws.send(json.dumps({"type": "intent", "intent": "level", "level": (i // 50) % 7 - 3,
                                                  "cid": i}))
                        await ws.send(json.dumps({"type": "intent", "intent": "go", "cid": i + 1}))
                    await asyncio.sleep(0.1)
                await ws.send(json.dumps({"type": "intent", "intent": "stop"}))
                rd.cancel()
        except Exception as exc:  # noqa: BLE001 - reported, the soak goes on
            self.errors.append(f"operator: {exc!r}")

    async def _viewer(self, end: float) -> None:
        import websockets

        from server.link.live import unpack_frame

        url = self.url.replace("http://", "ws://") + f"/ws/live/{ROBOT}"
        try:
            async with websockets.connect(url, max_size=None) as ws:
                while time.monotonic() < end:
                    try:
                        msg = await asyncio.wait_for(ws.recv(), 1.0)
                    except asyncio.TimeoutError:
                        continue
                    header = unpack_frame(msg)[0]
                    self.viewer_frames += 1
                    await ws.send(json.dumps({"ack": header["seq"]}))
        except Exception as exc:  # noqa: BLE001
            self.errors.append(f"viewer: {exc!r}")

    def _report(self, elapsed: float) -> dict[str, Any]:
        out: dict[str, Any] = {"benchmark": "soak", "minutes": round(elapsed / 60, 2), "rate_hz": 30,
                               "samples": self.samples, "sessions": self.sessions, "errors": self.errors}
        warm = [s for s in self.samples if s["minute"] >= min(5.0, self.minutes / 4)]
        for proc in ("server", "agent"):
            key = f"{proc}_rss_mb"
            vals = [(s["minute"], s[key]) for s in warm if s[key] is not None]
            rss = {"first_mb": vals[0][1] if vals else None, "last_mb": vals[-1][1] if vals else None,
                   "min_mb": min((v for _, v in vals), default=None), "max_mb": max((v for _, v in vals), default=None),
                   "slope_mb_per_h": slope_mb_per_h(vals)}
            rss["flat"] = memory_flat(rss)
            out[f"{proc}_rss"] = rss
        tot = {k: sum(s[k] for s in self.sessions) for k in
               ("frames", "frames_in_file", "lost_gap", "lost_overflow", "lost_bad", "agent_missed_ticks",
                "published_between_states", "recorded_between_states", "lost_in_transport")}
        out["frames"] = tot
        out["frames_ok"] = all(s["frames"] == s["frames_in_file"] for s in self.sessions) and \
            tot["lost_overflow"] == 0 and tot["lost_bad"] == 0 and tot["lost_in_transport"] == 0
        out["viewer_fps"] = round(self.viewer_frames / elapsed, 1) if elapsed else None
        if self.pongs:
            p = sorted(self.pongs)
            out["ping_rtt_ms"] = {"p50": round(p[len(p) // 2], 2), "p99": round(p[int(len(p) * 0.99)], 2), "n": len(p)}
        out["cpus"] = os.cpu_count()
        return out


def main() -> None:
    if len(sys.argv) == 5 and sys.argv[1] == "--child-server":
        child_server(sys.argv[2], int(sys.argv[3]), sys.argv[4])
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--rotate-minutes", type=float, default=10.0, help="Start a new recording this often.")
    ap.add_argument("--sample-seconds", type=float, default=60.0, help="RSS sampling period.")
    a = ap.parse_args()
    print(json.dumps(asyncio.run(Soak(a.minutes, a.rotate_minutes, a.sample_seconds).run())))


if __name__ == "__main__":
    main()
