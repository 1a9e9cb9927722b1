"""Faults, each injected for real: the agent killed mid-recording, the server killed with -9,
the disk filling up during a recording, a training job killed.

What must hold: the robot stops when it should, recordings are kept (closed cleanly or
recovered, with the gap marked), and nothing is left half-done without saying so.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator, NoReturn

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _wait(pred: Any, timeout: float, step: float = 0.05) -> bool:
    """Re-check ``pred`` until it holds or ``timeout`` passes (for conditions in other processes)."""
    gate = threading.Event()
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return False
        gate.wait(step)
    return True


def _events(path: Path) -> list[dict[str, Any]]:
    from server.recording.summary import decoded

    return [json.loads(ros.data) for _, _, ros in decoded(path, topics=["/steerlab/events"])]


def _agent_proc(endpoint: str, robot_id: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "server.cli", "agent", "--sim", "--world", "empty_room",
                             "--robot-id", robot_id, "--rate", "30", "--connect", endpoint, "--log-level", "WARNING"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


LOST_TIMEOUT_S = 6.0
"""How long the server waits for a lost robot before it ends the recording; short, to wait for
the give-up."""
COMEBACK_WINDOW_S = 60.0
"""The give-up window while a restarted agent process (Python, MuJoCo) comes back: 2.9 s on a busy
machine, 8 s once with a training job on both cores."""


@pytest.fixture
def fast_server(server_settings: Any) -> Iterator[Any]:
    """The real app, declaring a robot lost after 1 s and ending its recording LOST_TIMEOUT_S later."""
    from server.cli.serve import BackgroundServer

    server_settings.robot_lost_s = 1.0
    server_settings.recording_lost_timeout_s = LOST_TIMEOUT_S
    with BackgroundServer(server_settings) as srv:
        yield srv


def test_agent_killed_mid_recording_marks_the_gap_and_ends_the_session(fast_server: Any, zenoh_endpoint: str) -> None:
    s = fast_server.services
    rid = "kill1"
    agent = _agent_proc(zenoh_endpoint, rid)
    try:
        assert s.bridge.wait_for(lambda: (r := s.bridge.robot(rid, create=False)) is not None and r.alive
                                 and r.state is not None, 60), "agent never came up"
        sid = httpx.post(f"{fast_server.url}/api/recording/{rid}/start", json={"operator": "t"}, timeout=10).json()["session_id"]
        assert _wait(lambda: (s.recorder.status(rid) or {}).get("frames", 0) >= 20, 20)
        # 1: the agent dies and comes back before the recording gives up on it (the watcher reads
        # the window from the live settings at every tick).
        s.settings.recording_lost_timeout_s = COMEBACK_WINDOW_S
        agent.send_signal(signal.SIGKILL)
        agent.wait(10)
        assert s.bridge.wait_for(lambda: not s.bridge.robot(rid).alive, 5), "liveliness never dropped"
        agent = _agent_proc(zenoh_endpoint, rid)
        assert s.bridge.wait_for(lambda: s.bridge.robot(rid).alive, 30)
        before = s.recorder.status(rid)["frames"]
        assert _wait(lambda: (s.recorder.status(rid) or {}).get("frames", 0) >= before + 10, 20)
        assert s.recorder.status(rid)["session_id"] == sid  # the same session goes on
        # 2: it dies for good: the session is ended by the server.
        s.settings.recording_lost_timeout_s = LOST_TIMEOUT_S
        agent.send_signal(signal.SIGKILL)
        agent.wait(10)
        killed = time.monotonic()
        assert _wait(lambda: rid in s.recording_ended, LOST_TIMEOUT_S + 10), "the session was never ended"
        ended_after = time.monotonic() - killed
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait()
    print(json.dumps({"session_ended_after_kill_s": round(ended_after, 3)}))
    # the watcher stamps "lost" with its tick's clock reading, a few ms either side of this test's
    assert LOST_TIMEOUT_S - 0.25 <= ended_after < LOST_TIMEOUT_S + 6.0, ended_after
    ended = s.recording_ended[rid]
    assert "robot lost" in ended["reason"] and ended["session"]["status"] == "complete", ended
    row = httpx.get(f"{fast_server.url}/api/recording/{rid}/sessions", timeout=5).json()[0]
    assert row["id"] == sid and row["status"] == "complete" and row["frames"] >= 30
    events = _events(Path(fast_server.settings.data_dir) / row["path"])
    kinds = [e["type"] for e in events]
    assert kinds.count("robot_lost") == 2 and kinds.count("robot_back") == 1, kinds
    assert "seq_reset" in kinds and kinds[-1] == "ended", kinds  # the restarted agent counts from 1 again
    lost = next(e for e in events if e["type"] == "robot_lost")
    assert lost["reason"] == "liveliness" and lost["last_seq"] > 0
    back = next(e for e in events if e["type"] == "robot_back")
    assert 0 < back["lost_s"] < 30


def test_a_restarted_agent_gets_the_state_timeout_from_its_new_token(fast_server: Any) -> None:
    """The old process's last State does not make a restarted agent lost before it could send one."""
    import asyncio

    from server.services import _watch_tick

    s = fast_server.services
    lost_s = s.settings.robot_lost_s
    robot = s.bridge.robot("restart1")
    token = time.time()
    robot.first_seen = robot.state_received = token - 5 * lost_s  # the killed process's last State
    robot.alive, robot.alive_since = True, token  # the new process's token, no State from it yet
    lost: dict[str, float] = {}
    asyncio.run(_watch_tick(s, lost, token + 0.5 * lost_s))
    assert "restart1" not in lost
    asyncio.run(_watch_tick(s, lost, token + 1.5 * lost_s))  # still no State: now it is lost
    assert "restart1" in lost


class SpyDrive:
    """Wraps the sim drive; records when the agent stops it."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.stopped_at: float | None = None
        self.stopped = threading.Event()
        self.moving = False

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def apply(self, linear: float, angular: float) -> None:
        self.moving = linear != 0 or angular != 0
        self.inner.apply(linear, angular)

    def stop(self) -> None:
        if self.moving:
            self.stopped_at, self.moving = time.monotonic(), False
            self.stopped.set()
        self.inner.stop()


def _serve(data: Path, port: int, endpoint: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--no-auth", "--data-dir", str(data),
                             "--port", str(port), "--listen", endpoint, "--log-level", "warning"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _health(url: str) -> dict[str, Any] | None:
    try:
        return httpx.get(f"{url}/api/health", timeout=1).json()
    except httpx.HTTPError:
        return None


def test_server_killed_with_9_stops_the_robot_in_cmd_timeout_and_recovers_the_recording(
        tmp_path: Path, zenoh_endpoint: str) -> None:
    from websockets.sync.client import connect

    from robot_agent.agent import Agent, AgentConfig
    from robot_agent.zenoh_config import connector
    from server.cli.serve import free_port
    from tests.conftest import build_test_sim

    data, port = tmp_path / "data", free_port()
    url = f"http://127.0.0.1:{port}"
    server = _serve(data, port, zenoh_endpoint)
    cam, drive, world = build_test_sim("empty_room", 0)
    spy = SpyDrive(drive)
    agent = Agent(AgentConfig(robot_id="sim1", rate_hz=30, cmd_timeout=0.3), cam, spy, connector(zenoh_endpoint), world=world)
    agent.start()
    try:
        assert _wait(lambda: (h := _health(url)) is not None and h["robots"] == 1, 60), "server/agent never up"
        sid = httpx.post(f"{url}/api/recording/sim1/start", json={"operator": "t"}, timeout=10).json()["session_id"]
        with connect(url.replace("http://", "ws://") + "/ws/control/sim1?name=op") as ws:
            ws.send(json.dumps({"type": "intent", "intent": "go", "cid": 1}))
            assert _wait(lambda: agent._stop_reason is None and spy.moving, 5), "the robot never drove"
            # Keep the operator's heartbeat going; wait until the recording has made a chunk durable.
            assert _wait(lambda: (ws.send('{"type":"ping"}') or True)
                         and httpx.get(f"{url}/api/recording/sim1", timeout=2).json()["durable_frames"] > 30, 20)
            spy.stopped.clear()
            server.send_signal(signal.SIGKILL)
            killed = time.monotonic()
            server.wait(10)
            assert spy.stopped.wait(2), "the robot kept driving after the server died"
        last_cmd_age = (spy.stopped_at - killed)
        print(json.dumps({"robot_stopped_after_server_kill_s": round(last_cmd_age, 3)}))
        state = agent._state()
        assert state.stop_reason == "cmd_timeout" and state.applied["linear"] == 0.0, state
        assert last_cmd_age <= 0.3 + 0.1, f"stopped {last_cmd_age:.3f} s after the kill (cmd_timeout 0.3 s)"
        # Restart on the same data dir: the recording is recovered.
        server = _serve(data, port, zenoh_endpoint)
        assert _wait(lambda: _health(url) is not None, 60)
        health = _health(url)
        assert health is not None and sid in health["recovered"], health
        row = httpx.get(f"{url}/api/recording/sim1/sessions", timeout=5).json()[0]
        assert row["id"] == sid and row["status"] == "recovered" and row["frames"] > 30, row
        assert (data / row["path"]).exists() and (data / row["crashed_path"]).exists()
        # The agent, which kept running, reconnects to the new server by itself.
        assert _wait(lambda: (_health(url) or {}).get("robots") == 1, 30), "the agent never reconnected"
    finally:
        agent.stop()
        if server.poll() is None:
            server.send_signal(signal.SIGINT)
            try:
                server.wait(20)
            except subprocess.TimeoutExpired:
                server.kill()


@pytest.fixture
def small_disk(data_dir: Path, skip_or_fail: Callable[[str], NoReturn]) -> Iterator[Path]:
    """``<data>/recordings`` on an 8 MiB tmpfs of its own."""
    rec = data_dir / "recordings"
    rec.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(rec)], capture_output=True, text=True)
    if r.returncode != 0:
        skip_or_fail(f"cannot mount a tmpfs here (needs root/CAP_SYS_ADMIN): {r.stderr.strip()}")
    try:
        yield rec
    finally:
        subprocess.run(["umount", "-l", str(rec)], check=False)


def test_disk_full_stops_the_recording_with_a_message_and_keeps_a_valid_file(
        small_disk: Path, server_settings: Any, start_agent: Any) -> None:
    from server.cli.serve import BackgroundServer
    from server.recording.summary import scan

    with BackgroundServer(server_settings) as srv:
        s = srv.services
        start_agent("sim1")
        assert s.bridge.wait_for(lambda: (r := s.bridge.robot("sim1", create=False)) is not None and r.state is not None, 30)
        sid = httpx.post(f"{srv.url}/api/recording/sim1/start", json={"operator": "t"}, timeout=10).json()["session_id"]
        assert _wait(lambda: "sim1" in s.recording_ended, 40), "the recording was never stopped"
        ended = s.recording_ended["sim1"]
        assert httpx.get(f"{srv.url}/api/recording/sim1", timeout=5).json() is None
    assert "No space left on device" in ended["reason"], ended
    row = ended["session"]
    assert row["id"] == sid and row["status"] == "recovered" and "No space" in row["error"], row
    path = Path(server_settings.data_dir) / row["path"]
    facts = scan(path)  # readable to the end
    assert facts.frames == row["frames"] > 10
    assert facts.metadata["steerlab.recovery"]["in_place"] == "True"
    assert not list(small_disk.glob("*.recovering"))
    assert _events(path)[-1]["type"] == "recovered"


def test_killed_training_job_is_marked_failed_and_resumes(tmp_path: Path) -> None:
    from server.catalog import Catalog
    from server.catalog import jobs as J
    from server.catalog import runs as R
    from server.jobs import JobQueue
    from server.learn import service
    from server.synthetic.dataset import make_synthetic_dataset
    from server.settings import DataDir

    paths = DataDir(tmp_path / "data").ensure()
    make_synthetic_dataset(paths.datasets / "tiny", n=20, seed=2)
    catalog = Catalog(paths.catalog)
    run_id = service.create_run(catalog, paths, "tiny", model="netgated", preset="tiny", epochs=10_000, lr=1e-3,
                                amp="off").id
    epochs = threading.Event()
    resumed: dict[str, Any] = {}
    q = JobQueue(catalog, paths, poll_s=0.2)
    q.listeners.append(lambda p: p.get("type") == "epoch" and epochs.set())
    q.listeners.append(lambda p: p.get("type") == "start" and resumed.setdefault(p["job_id"], p.get("resumed_at", 0)))
    q.start()
    try:
        job = q.submit("train", {"run_id": run_id}, run_id)
        assert epochs.wait(90), "training never finished an epoch"
        pid = J.get_job(catalog, job.id).pid
        os.kill(pid, signal.SIGKILL)
        done = q.wait(job.id, timeout=30)
        assert done.status == "failed" and done.returncode == -signal.SIGKILL, done
        run = R.get_run(catalog, run_id)
        assert (paths.runs / run_id / "last.pt").exists()  # resumable
        again = q.submit("train", {"run_id": run_id}, run_id)
        assert _wait(lambda: again.id in resumed, 60), "the resumed job never started"
        assert resumed[again.id] > 0, "training started from scratch instead of resuming"
        q.cancel(again.id)
        assert q.wait(again.id, timeout=30).status == "cancelled"
    finally:
        q.stop()
        catalog.close()
    assert run is not None and run.status == "failed", run  # the queue marks what the dead worker could not


def test_recovery_without_room_for_a_copy_finishes_the_file_in_place(tmp_path: Path, monkeypatch: Any) -> None:
    """The disk-full path without a tmpfs: a file cut mid-chunk, and no room for the copy."""
    import errno

    from server.recording import recover
    from server.recording.summary import scan
    from tests.test_bad_input import _recording

    good = _recording(tmp_path / "src", n=90)
    data = good.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])

    def no_room(*_: Any) -> Any:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(recover, "_copy_complete", no_room)
    rec = recover.recover_file(cut)
    assert rec.in_place and rec.crashed_path is None and 0 < rec.messages
    facts = scan(cut)
    assert 0 < facts.frames < 90 and facts.metadata["steerlab.recovery"]["why"].startswith("disk full")
    assert _events(cut)[-1]["type"] == "recovered"
    assert cut.stat().st_size < len(data) * 0.7 + 1024  # cut at the last complete record, plus a footer


def _crash_at_a_record_boundary(paths: Any, catalog: Any, n: int) -> tuple[str, Path]:
    """A session whose process "died" right after a chunk was written: whole records, no
    footer, nothing partial to cut off (the worst case for finishing a file on a full disk)."""
    from server.recording import RecordingManager
    from server.synthetic.framesets import framesets

    rec = RecordingManager(paths, catalog, chunk_bytes=64 * 1024)
    sid = rec.start("r1", {"operator": "t"})
    for fs in framesets(n, distinct=4):
        rec.on_frameset("r1", fs, time.time_ns())
    session = rec._active.pop("r1")
    session.finish()  # the writer drained its queue ...
    session.writer.flush()  # ... and its last chunk is on disk
    session.writer.abort()  # then the process died: no summary, no footer
    path = paths.root / f"recordings/{sid}.mcap"
    # End the file on a page boundary with one more whole record, so the footer needs a new page.
    from mcap.data_stream import RecordBuilder
    from mcap.records import Metadata

    page = os.sysconf("SC_PAGE_SIZE")
    pad = (-(path.stat().st_size + 29)) % page  # a Metadata "pad" {"x": pad bytes} takes 29 + pad
    b = RecordBuilder()
    Metadata("pad", {"x": "a" * pad}).write(b)
    with open(path, "ab") as f:
        f.write(b.end())
    assert path.stat().st_size % page == 0
    return sid, path


def _fill(folder: Path) -> None:
    """Fill the filesystem of ``folder`` to the last byte."""
    with open(folder / "filler", "wb", buffering=0) as f:
        block = b"\xff" * 65536
        while block:
            try:
                f.write(block)
            except OSError:
                block = block[: len(block) // 2]


def test_a_full_disk_with_nothing_to_cut_still_closes_the_file(small_disk: Path, data_dir: Path) -> None:
    from server.catalog.db import Catalog
    from server.catalog import sessions as db
    from server.recording import RecordingManager
    from server.recording.summary import scan
    from server.settings import DataDir

    paths = DataDir(data_dir).ensure()
    cat = Catalog(paths.catalog)
    try:
        # Without the reserve the footer does not fit: the session fails, its file stays unfinished.
        bare, bare_path = _crash_at_a_record_boundary(paths, cat, 40)
        (small_disk / ".steerlab-reserve").unlink()
        _fill(small_disk)
        RecordingManager(paths, cat).recover_unfinished()
        failed = db.get(cat, bare)
        assert failed.status == "failed" and "No space left" in (failed.error or ""), failed
        (small_disk / "filler").unlink()

        # With it (held by every recorder): the reserve is given up and the file is closed in place.
        sid, path = _crash_at_a_record_boundary(paths, cat, 40)
        assert (small_disk / ".steerlab-reserve").stat().st_size > 0
        bare_path.unlink()
        _fill(small_disk)
        assert RecordingManager(paths, cat).recover_unfinished() == [sid]
        row = db.get(cat, sid)
        assert row.status == "recovered" and row.frames == 40, row
        assert scan(path).frames == 40
        assert _events(path)[-1]["type"] == "recovered"
        assert not (small_disk / ".steerlab-reserve").exists()
        # Room again: the next recorder holds a new reserve.
        (small_disk / "filler").unlink()
        RecordingManager(paths, cat)
        assert (small_disk / ".steerlab-reserve").stat().st_size > 0
    finally:
        cat.close()
