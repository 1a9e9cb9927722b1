"""The agent with a test client over real Zenoh peers on loopback, driving the MuJoCo sim."""

from __future__ import annotations

import gc
import itertools
import os
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Iterator

import pytest

from robot_agent.agent import Agent, AgentConfig
from robot_agent.protocol import Command, Frameset, Keys, Mode, State
from robot_agent.zenoh_config import connector, free_tcp_endpoint, listener

from robot_agent.sim import build_sim

RATE = 30.0
TIMEOUT = 0.3


class Client:
    """The server's side of the link: collects framesets and states, sends commands."""

    def __init__(self, endpoint: str, robot_id: str) -> None:
        import zenoh

        self.keys = Keys(robot_id)
        self.session = listener(endpoint).open()
        self.frames: list[tuple[int, Frameset]] = []
        self.states: list[State] = []
        self.cond = threading.Condition()
        self.subs = [
            self.session.declare_subscriber(self.keys.frames, self._on_frame),
            self.session.declare_subscriber(self.keys.state, self._on_state),
        ]
        # BLOCK, not the server's DROP: these tests are about the agent, not about a busy link.
        self.pub = self.session.declare_publisher(
            self.keys.cmd, priority=zenoh.Priority.REAL_TIME, express=True, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.seq = 0

    def _on_frame(self, sample: Any) -> None:
        fs = Frameset.decode(sample.payload.to_bytes())
        with self.cond:
            self.frames.append((time.time_ns(), fs))
            self.cond.notify_all()

    def _on_state(self, sample: Any) -> None:
        st = State.decode(sample.payload.to_bytes())
        with self.cond:
            self.states.append(st)
            self.cond.notify_all()

    def send(self, angular: float, linear: float = 0.1, mode: Mode = Mode.TELEOP) -> Command:
        self.seq += 1
        cmd = Command(self.seq, time.time_ns(), linear, angular, mode, "test")
        self.pub.put(cmd.encode())
        return cmd

    def wait_for(self, pred: Callable[[], Any], timeout: float = 10.0) -> Any:
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                value = pred()
                if value:
                    return value
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError("condition not met in time")
                self.cond.wait(left)

    def drive_until(self, angular: float, pred: Callable[[], Any], timeout: float = 10.0) -> Any:
        """Send ``angular`` at 20 Hz, as the server does, until ``pred`` holds."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.send(angular)
            with self.cond:
                value = pred()
                if value:
                    return value
                self.cond.wait(0.05)
        raise AssertionError("condition not met while driving")

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


@pytest.fixture()
def link() -> Iterator[tuple[Client, Agent]]:
    ep = free_tcp_endpoint()
    client = Client(ep, "t1")
    cam, drive, world = build_sim("empty_room", seed=0, realtime=True, noise=False, camera_hz=RATE)
    agent = Agent(AgentConfig(robot_id="t1", rate_hz=RATE, cmd_timeout=TIMEOUT), cam, drive, connector(ep), world=world)
    agent.start()
    try:
        client.wait_for(lambda: client.states)
        yield client, agent
    finally:
        agent.stop()
        client.close()


def test_framesets_arrive_with_increasing_seq(link: tuple[Client, Agent]) -> None:
    client, _ = link
    client.wait_for(lambda: len(client.frames) >= 10)
    seqs = [fs.seq for _, fs in client.frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    fs = client.frames[-1][1]
    assert (fs.intrinsics.width, fs.intrinsics.height) == (240, 240)
    assert client.states[-1].stop_reason == "no_command"


def test_commands_turn_the_robot_and_label_the_frames(link: tuple[Client, Agent]) -> None:
    client, _ = link
    yaw0 = client.wait_for(lambda: client.states and client.states[-1].pose)[2]
    client.drive_until(0.3, lambda: client.states[-1].pose[2] - yaw0 > 0.15)
    sent = client.send(0.2)
    fs = client.wait_for(lambda: next((f for _, f in client.frames if f.applied.seq == sent.seq), None))
    assert fs.applied.angular == pytest.approx(0.2) and fs.applied.linear == pytest.approx(0.1)
    assert fs.applied.mode == Mode.TELEOP
    # Left is positive yaw; now turn right and see yaw go down.
    yaw1 = client.states[-1].pose[2]
    client.drive_until(-0.3, lambda: client.states[-1].pose[2] < yaw1 - 0.1)
    st = client.states[-1]
    assert st.watchdog_ok and st.stop_reason is None


def test_robot_stops_within_cmd_timeout_plus_a_tick(link: tuple[Client, Agent]) -> None:
    client, _ = link
    client.drive_until(0.1, lambda: any(f.applied.linear > 0 for _, f in client.frames))
    last = client.send(0.1)
    stop_frame = client.wait_for(
        lambda: next(
            (f for _, f in client.frames if f.applied.seq == last.seq and f.applied.linear == 0.0),
            None,
        )
    )
    elapsed = (stop_frame.capture_ns - last.stamp_ns) / 1e9
    # The watchdog stops the drive within cmd_timeout; the next capture shows it within a tick.
    assert elapsed <= TIMEOUT + 1 / RATE + 0.03, elapsed
    st = client.wait_for(lambda: client.states[-1].stop_reason == "cmd_timeout" and client.states[-1])
    assert not st.watchdog_ok


def test_stop_mode_halts_at_once(link: tuple[Client, Agent]) -> None:
    client, _ = link
    client.drive_until(0.0, lambda: any(f.applied.linear > 0 for _, f in client.frames))
    stop = client.send(0.0, mode=Mode.STOP)
    fs = client.wait_for(lambda: next((f for _, f in client.frames if f.applied.seq == stop.seq), None))
    assert fs.applied.linear == 0.0 and fs.applied.mode == Mode.STOP


def test_garbage_is_counted_and_ignored(link: tuple[Client, Agent]) -> None:
    client, agent = link
    for junk in (b"", b"\x00" * 3, b"STL\x01\x01garbage", os.urandom(300), b"STL\x02\x01" + bytes(40)):
        client.pub.put(junk)
    good = client.send(-0.2)
    fs = client.wait_for(lambda: next((f for _, f in client.frames if f.applied.seq == good.seq), None))
    assert fs.applied.angular == pytest.approx(-0.2)
    st = client.wait_for(lambda: client.states[-1].decode_errors >= 5 and client.states[-1])
    assert st.decode_errors == 5


def test_out_of_order_and_unsafe_commands(link: tuple[Client, Agent]) -> None:
    client, _ = link
    big = client.send(5.0, linear=3.0)  # clamped to 0.3 rad/s and 0.1 m/s
    fs = client.wait_for(lambda: next((f for _, f in client.frames if f.applied.seq == big.seq), None))
    assert (fs.applied.linear, fs.applied.angular) == (pytest.approx(0.1), pytest.approx(0.3))
    old = Command(big.seq - 1, time.time_ns(), 0.1, -0.3, Mode.TELEOP, "test")
    client.pub.put(old.encode())
    st = client.wait_for(lambda: client.states[-1].commands_rejected >= 1 and client.states[-1])
    assert st.applied["seq"] == big.seq


def test_agent_cli_shuts_down_cleanly_on_sigterm() -> None:
    ep = free_tcp_endpoint()
    client = Client(ep, "cli1")
    alive = threading.Event()
    gone = threading.Event()

    def on_token(sample: Any) -> None:
        import zenoh

        (gone if sample.kind == zenoh.SampleKind.DELETE else alive).set()

    tok = client.session.liveliness().declare_subscriber("steerlab/cli1/alive", on_token)
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "agent", "--sim", "--world", "empty_room", "--robot-id", "cli1", "--connect", ep],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        assert alive.wait(60), "agent never declared its liveliness token"
        client.wait_for(lambda: client.frames, timeout=30)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, out.decode()
        assert b"agent stopped" in out
        assert gone.wait(10), "liveliness token was not withdrawn"
        assert client.wait_for(lambda: client.states and client.states[-1].stop_reason == "shutdown")
    finally:
        if proc.poll() is None:
            proc.kill()
        tok.undeclare()
        client.close()


def _collect(encoder: str, n: int) -> tuple[list[Frameset], int]:
    """``n``+ framesets from an agent faster than real time (BLOCK, so none is dropped), then stop it."""
    ep = free_tcp_endpoint()
    client = Client(ep, "enc")
    cam, drive, world = build_sim("empty_room", seed=3, realtime=False, noise=True, camera_hz=RATE)
    agent = Agent(AgentConfig(robot_id="enc", rate_hz=RATE, realtime=False, speed=0, encoder=encoder), cam, drive,
                  connector(ep), world=world)
    agent.start()
    try:
        client.wait_for(lambda: len(client.frames) >= n, timeout=30)
    finally:
        agent.stop()
    try:
        sent = agent.counters.frames_sent
        client.wait_for(lambda: len(client.frames) >= sent)  # everything captured before the stop is published
        return [fs for _, fs in client.frames], sent
    finally:
        client.close()


def test_threaded_encoder_sends_the_same_framesets_in_order_as_inline_encoding() -> None:
    threaded, sent = _collect("threads", 40)
    inline, _ = _collect("inline", 40)
    assert len(threaded) == sent and [fs.seq for fs in threaded] == list(range(1, sent + 1))
    for a, b in zip(threaded[:40], inline[:40], strict=True):
        assert (a.seq, a.applied, a.intrinsics) == (b.seq, b.applied, b.intrinsics)
        assert a.color_jpeg == b.color_jpeg and a.depth_png == b.depth_png  # same sim, same noise, same codec
    steps = {b.capture_ns - a.capture_ns for a, b in itertools.pairwise(threaded[:40])}
    assert steps == {round(1e9 / RATE)}
    with pytest.raises(ValueError, match="encoder"):
        AgentConfig(encoder="gpu").validate()


def test_loop_priority_puts_only_the_loop_thread_under_sched_fifo(caplog: pytest.LogCaptureFixture) -> None:
    """``loop_priority`` asks for SCHED_FIFO on the loop thread alone. Where the system grants it
    (root, CAP_SYS_NICE, an rtprio limit) the loop thread runs FIFO and the rest of the process
    does not; where it refuses, the agent says so once and the loop runs at normal priority.
    Either way frames flow."""
    for bad in (-1, 100):
        with pytest.raises(ValueError, match="loop_priority"):
            AgentConfig(loop_priority=bad).validate()
    ep = free_tcp_endpoint()
    client = Client(ep, "rt")
    cam, drive, world = build_sim("empty_room", seed=1, camera_hz=RATE)
    agent = Agent(AgentConfig(robot_id="rt", rate_hz=RATE, loop_priority=7), cam, drive, connector(ep), world=world)
    with caplog.at_level("WARNING", logger="steerlab.agent"):
        agent.start()
        try:
            client.wait_for(lambda: len(client.frames) >= 3, timeout=20)
            assert agent._thread is not None and agent._thread.native_id is not None
            policy = os.sched_getscheduler(agent._thread.native_id)
            got = agent.counters.loop_priority
            if got:
                assert got == 7 and policy == os.SCHED_FIFO
                assert os.sched_getparam(agent._thread.native_id).sched_priority == 7
            else:
                assert policy == os.SCHED_OTHER
                assert any("SCHED_FIFO" in r.getMessage() for r in caplog.records)
            assert os.sched_getscheduler(0) == os.SCHED_OTHER  # this (the test's) thread is untouched
        finally:
            agent.stop()
            client.close()


class _StallingCamera:
    """The sim camera, slow to open (as a real one is) and stalling once, on its ``stall_at``-th frame."""

    def __init__(self, camera: Any, start_s: float, stall_at: int, stall_s: float) -> None:
        self._camera, self._start_s, self._stall_at, self._stall_s = camera, start_s, stall_at, stall_s
        self.captures = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._camera, name)

    def start(self) -> None:
        time.sleep(self._start_s)
        self._camera.start()

    def _stall(self) -> None:
        self.captures += 1
        if self.captures == self._stall_at:
            time.sleep(self._stall_s)

    def capture(self) -> Any:
        self._stall()
        return self._camera.capture()

    def capture_deferred(self) -> Any:
        self._stall()
        return self._camera.capture_deferred()


def test_a_missed_tick_is_counted_once_and_its_cause_kept() -> None:
    """Opening the camera is not a run of missed ticks, and the objects alive at start are frozen
    out of the garbage collector's full scans; a capture that stalls for four periods makes the
    loop miss ticks, and the tick timing keeps that tick's phases, with the capture as the
    longest, and its wall time split into CPU run, waiting for a core and blocked."""
    ep = free_tcp_endpoint()
    client = Client(ep, "miss")
    sim_cam, drive, world = build_sim("empty_room", seed=2, realtime=True, noise=False, camera_hz=RATE)
    cam = _StallingCamera(sim_cam, start_s=0.5, stall_at=10, stall_s=4 / RATE)
    agent = Agent(AgentConfig(robot_id="miss", rate_hz=RATE), cam, drive, connector(ep), world=world)  # type: ignore[arg-type]
    gc.unfreeze()
    agent.start()
    try:
        client.wait_for(lambda: len(client.frames) >= 20, timeout=20)
        # In real time the agent froze what was alive at its start: a full collection is then cheap.
        assert gc.get_freeze_count() > 1000
    finally:
        agent.stop()
        client.close()
        gc.unfreeze()
    seqs = [fs.seq for _, fs in client.frames]
    summary = agent.tick_timing.summary()
    misses = summary["misses"]
    assert all(m["wake"] < 250 for m in misses)  # the half second of opening the camera is no tick's lateness
    assert agent.counters.frames_dropped >= 3 and sum(m["missed"] for m in misses) == agent.counters.frames_dropped
    stalled = next(m for m in misses if m["tick"] == 10)  # the tenth tick's capture stalled
    assert stalled["capture"] >= 4000 / RATE and summary["longest_phase"].get("capture", 0) >= 1
    assert summary["max_ms"]["capture"] >= stalled["capture"]
    if os.path.exists("/proc/thread-self/schedstat"):  # Linux: the stall was a wait, not work
        # The sim camera renders once as it opens, so the first tick does no GL start-up work.
        assert not any(m["tick"] == 1 and m["cpu_ms"] > 60 for m in misses), misses
        assert stalled["blocked_ms"] >= 0.8 * 4000 / RATE > stalled["cpu_ms"]
        assert stalled["blocked_ms"] + stalled["cpu_ms"] + stalled["runqueue_ms"] <= sum(
            stalled[p] for p in ("capture", "encode", "publish", "decide", "state", "step")) + 0.01  # each rounded to 1 us
    # The stall's missed ticks are one gap in the frames' seq (misses after the last frame received
    # are counted too, hence at most).
    assert any(b - a == 1 + stalled["missed"] for a, b in itertools.pairwise(seqs)), seqs
    assert seqs[-1] - seqs[0] + 1 - len(seqs) <= agent.counters.frames_dropped
