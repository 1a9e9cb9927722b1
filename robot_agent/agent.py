"""The robot agent: a fixed-rate loop that streams framesets and applies safe commands.

Each tick captures an RGB-D frame and publishes it as one :class:`~robot_agent.protocol.Frameset`
labelled with the command being applied at capture, then takes the newest valid command through
the :class:`~robot_agent.safety.CommandGate` and drives. Commands that arrive between ticks are
applied at once from the Zenoh callback, so command latency does not wait for the next frame.
State is published at ``state_hz``. A local command source (the sim expert) drives only while no
operator command is live, so a person can always take over; an autopilot (a trained model) is
asked every tick and steers only while the operator's commands ask for autopilot mode.
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

from robot_agent import codec
from robot_agent.backends.errors import CameraTimeout, DeviceUnavailable
from robot_agent.frame_encoder import FrameEncoder
from robot_agent.hardware.base import Camera, CameraFrame, Drive
from robot_agent.realtime import realtime_priority
from robot_agent.tick_timing import TickTiming
from robot_agent.protocol import (
    AppliedCommand,
    Command,
    Frameset,
    Keys,
    Mode,
    ProtocolError,
    State,
)
from robot_agent.safety import ANGULAR_LIMIT, LINEAR_SPEED, CommandGate, Decision, quantize_angular
from robot_agent.zenoh_config import ZenohSettings

log = logging.getLogger("steerlab.agent")

MAX_RATE_HZ = 90.0
ENCODERS = ("threads", "inline")
WATCHDOG_PERIOD_S = 0.01


class CommandSource(Protocol):
    """Something on the robot that proposes commands: the sim expert, an autopilot."""

    name: str

    def propose(self, frame: CameraFrame, now_ns: int) -> tuple[float, float, Mode] | None:
        """(linear, angular, mode) to drive now, or None to leave the robot to the operator."""


class Labeler(Protocol):
    """Something that knows what the expert would do at each capture (the sim's expert)."""

    def label(self, now_ns: int) -> float | None:
        """The expert's angular velocity (rad/s) for the capture just taken, or None."""


@dataclass
class AgentConfig:
    """How the agent runs. ``speed`` only matters when ``realtime`` is False: 0 runs as fast as
    the machine allows, any other value paces the loop at that multiple of real time."""

    robot_id: str = "robot1"
    rate_hz: float = 30.0
    cmd_timeout: float = 0.3
    state_hz: float = 10.0
    jpeg_quality: int = codec.DEFAULT_JPEG_QUALITY
    realtime: bool = True
    speed: float = 0.0
    max_cmd_age: float | None = 1.0
    autodrive: bool = False
    autopilot_quantize: bool = True
    expert: dict[str, Any] = field(default_factory=dict)
    # "inline": encoding and publishing on the loop thread (the default: on a quiet 2-core machine it
    # cost less CPU per frame and gave a lower command p99 than "threads", docs/benchmarks.md);
    # "threads": the camera's noise model, JPEG / PNG encoding and publishing on two threads of
    # their own (robot_agent.frame_encoder), so the loop thread only renders and ticks.
    encoder: str = "inline"
    max_ticks: int | None = None
    """Stop capturing after this many ticks (offline collection of an exact length); None runs on."""
    wait_for_subscriber_s: float = 0.0
    """Before the first tick, wait up to this long for a subscriber of the frames, so that
    frame 1 is the first one anybody receives (offline collection: deterministic start)."""
    loop_priority: int = 0
    """0: the loop thread runs at the process's normal priority. 1..99: it asks Linux for
    ``SCHED_FIFO`` at that priority, as robot control loops do, so other work on the cores cannot
    make it miss a camera tick (the loop sleeps every tick, so it cannot starve the rest). Needs
    ``CAP_SYS_NICE`` or an ``rtprio`` limit; without them the agent logs once and runs on at
    normal priority."""
    freeze_gc: bool = True
    """In real time, once everything is built and the camera is open, collect garbage and move
    every object alive then out of the cyclic collector's reach (``gc.freeze``). A full
    collection of an agent process scanned its ~57,000 start-up objects in 27 to 50 ms on the
    loop thread, long enough to miss a tick; after the freeze it takes 0.01 ms. Frozen objects
    are still freed when nothing refers to them; only cycles among them are never collected."""

    def validate(self) -> None:
        Keys(self.robot_id)
        if not 0 < self.rate_hz <= MAX_RATE_HZ:
            raise ValueError(f"rate_hz must be in (0, {MAX_RATE_HZ}], got {self.rate_hz}")
        if self.state_hz < 10:
            raise ValueError("state_hz must be at least 10")
        if self.cmd_timeout <= 0:
            raise ValueError("cmd_timeout must be positive")
        if self.speed < 0:
            raise ValueError("speed must be >= 0")
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS}, not {self.encoder!r}")
        if self.max_ticks is not None and self.max_ticks < 1:
            raise ValueError("max_ticks must be at least 1")
        if not 0 <= self.loop_priority <= 99:
            raise ValueError(f"loop_priority must be 0 (normal) or 1..99 (SCHED_FIFO), got {self.loop_priority}")


class _Counters:
    """Health counters reported in State."""

    def __init__(self) -> None:
        self.frames_sent = 0
        self.frames_dropped = 0
        self.decode_errors = 0
        self.last_cmd_latency_ms: float | None = None
        self.fps = 0.0
        self.camera_error: str | None = None
        self.loop_priority = 0  # SCHED_FIFO priority the loop thread got (0: normal)


class Agent:
    """Runs the loop on its own thread between :meth:`start` and :meth:`stop`."""

    def __init__(
        self,
        config: AgentConfig,
        camera: Camera,
        drive: Drive,
        zenoh: ZenohSettings,
        world: Any = None,
        source: CommandSource | None = None,
        autopilot: CommandSource | None = None,
        on_applied: Callable[[Command, int], None] | None = None,
        labeler: Labeler | None = None,
    ) -> None:
        config.validate()
        self.config = config
        self.keys = Keys(config.robot_id)
        self.camera = camera
        self.drive = drive
        self.world = world
        self.zenoh_settings = zenoh
        self.source = source
        self.autopilot = autopilot
        self.labeler = labeler
        self._labeler_failed = False
        self._autopilot_angular: float | None = None
        self.on_applied = on_applied
        max_age = config.max_cmd_age if config.realtime else None
        self.gate = CommandGate(config.cmd_timeout, max_age)
        self.counters = _Counters()
        self.tick_timing = TickTiming()  # why a missed tick was missed (benchmarks read it)
        self._lock = threading.Lock()
        self._applied = AppliedCommand(0, 0.0, 0.0, Mode.STOP)
        self._stop_reason: str | None = "no_command"
        self._operator_rx_ns = 0
        self._local_seq = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._session: Any = None
        self._decl: list[Any] = []
        self._sim_ns = 0
        self._wall0_ns = 0
        self._frames_issued = 0  # framesets given a seq (published, or queued in the encoder)
        self._encoder: FrameEncoder | None = None
        self.started = threading.Event()
        self.finished = threading.Event()
        """Set when the loop has ended: after ``max_ticks``, on stop, or on a failure."""

    @property
    def session(self) -> Any:
        """The agent's open Zenoh session (after :meth:`start`), for services on the robot."""
        return self._session

    # -- clock -------------------------------------------------------------------------------

    def now_ns(self) -> int:
        """The loop's clock: wall time in real time, else sim time mapped to wall time."""
        if self.config.realtime:
            return time.time_ns()
        return self._wall0_ns + self._sim_ns

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Open devices and the Zenoh session, declare liveliness, and start the loop."""
        import zenoh

        self._wall0_ns = time.time_ns()
        self.drive.start()
        self.drive.stop()
        self._session = self.zenoh_settings.open()
        s = self._session
        # In real time a late frame is worth less than the next one, so the link may drop it
        # (the recorder counts the gap). Faster than real time nothing is waiting on the wall
        # clock, so unattended collection blocks instead of losing frames.
        frames_cc = zenoh.CongestionControl.DROP if self.config.realtime else zenoh.CongestionControl.BLOCK
        self._frames_pub = s.declare_publisher(self.keys.frames, priority=zenoh.Priority.DATA, congestion_control=frames_cc)
        self._state_pub = s.declare_publisher(
            self.keys.state, priority=zenoh.Priority.DATA_HIGH, congestion_control=zenoh.CongestionControl.DROP
        )
        if self.config.encoder == "threads":
            self._encoder = FrameEncoder(self._frames_pub.put, self.config.jpeg_quality, self._frame_sent)
        self._decl = [
            self._frames_pub,
            self._state_pub,
            s.declare_subscriber(self.keys.cmd, self._on_cmd_sample),
            s.liveliness().declare_token(self.keys.alive),
        ]
        self._thread = threading.Thread(target=self._run, name=f"agent-{self.config.robot_id}", daemon=True)
        self._thread.start()
        self._watchdog_thread = threading.Thread(target=self._watchdog, name="agent-watchdog", daemon=True)
        self._watchdog_thread.start()

    def stop(self) -> None:
        """Stop the robot, end the loop, and close every device and the Zenoh session."""
        self._stop.set()
        self.set_autopilot(None)
        for t in (self._thread, getattr(self, "_watchdog_thread", None)):
            if t is not None and t is not threading.current_thread():
                t.join(timeout=10)
        if self._encoder is not None:
            self._encoder.close()  # frames captured before the stop are still published
            self._encoder = None
        with self._lock:
            self._stop_reason = "shutdown"
            self._applied = AppliedCommand(self._applied.seq, 0.0, 0.0, Mode.STOP)
            try:
                self.drive.stop()
            except Exception:  # noqa: BLE001 - shutting down must go on
                log.exception("drive.stop failed during shutdown")
        if self._session is not None:
            try:
                self._state_pub.put(self._state().encode())
            except Exception:  # noqa: BLE001
                log.debug("final state not sent", exc_info=True)
            for d in reversed(self._decl):
                try:
                    d.undeclare()
                except Exception:  # noqa: BLE001
                    pass
            self._session.close()
            self._session = None
        if self._thread is None or not self._thread.is_alive():
            self.camera.close()  # the loop thread closes it; this covers a loop that never ran
        self.drive.close()

    @property
    def running(self) -> bool:
        """True while the loop thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    # -- commands ----------------------------------------------------------------------------

    def _on_cmd_sample(self, sample: Any) -> None:
        now = self.now_ns()
        try:
            cmd = Command.decode(sample.payload.to_bytes())
        except ProtocolError as exc:
            self.counters.decode_errors += 1
            if self.counters.decode_errors <= 10 or self.counters.decode_errors % 1000 == 0:
                log.warning("rejected command #%d on %s: %s", self.counters.decode_errors, self.keys.cmd, exc)
            return
        self._offer(cmd, now, operator=True)

    def _offer(self, cmd: Command, now_ns: int, *, operator: bool) -> None:
        with self._lock:
            if not self.gate.offer(cmd, now_ns):
                return
            if operator:
                self._operator_rx_ns = now_ns
                self.counters.last_cmd_latency_ms = max(0.0, (time.time_ns() - cmd.stamp_ns) / 1e6)
            self._apply(self.gate.decide(now_ns))
        if self.on_applied is not None:
            self.on_applied(cmd, time.time_ns())

    def _apply(self, decision: Decision) -> None:
        """Drive with ``decision``; the caller holds the lock.

        An operator command in autopilot mode asks the agent to steer itself: the steering
        then comes from the autopilot's newest output, and the operator's command stream is
        only the heartbeat (so autopilot stops too when the server goes quiet).
        """
        if decision.stop_reason is None and decision.applied.mode == Mode.AUTOPILOT:
            decision = self._autopilot_decision(decision)
        self._applied = decision.applied
        self._stop_reason = decision.stop_reason
        if decision.stop_reason is None:
            self.drive.apply(decision.applied.linear, decision.applied.angular)
        else:
            self.drive.stop()

    def _autopilot_decision(self, decision: Decision) -> Decision:
        a = decision.applied
        angular = self._autopilot_angular
        if self.autopilot is None or angular is None:
            return Decision(AppliedCommand(a.seq, 0.0, 0.0, Mode.AUTOPILOT), "no_model")
        if self.config.autopilot_quantize:
            angular = quantize_angular(angular)
        else:
            angular = max(-ANGULAR_LIMIT, min(ANGULAR_LIMIT, angular))
        return Decision(AppliedCommand(a.seq, LINEAR_SPEED, angular, Mode.AUTOPILOT), None)

    def set_autopilot(self, source: "CommandSource | None") -> None:
        """Install (or remove, with None) the autopilot that steers in autopilot mode."""
        with self._lock:
            old, self.autopilot, self._autopilot_angular = self.autopilot, source, None
        if old is not None and hasattr(old, "close"):
            old.close()

    def _watchdog(self) -> None:
        """Stop the robot when commands stop coming, independently of the capture loop.

        A camera that hangs must not keep the robot driving, so the command timeout is
        checked here every 10 ms rather than once per tick.
        """
        while not self._stop.wait(WATCHDOG_PERIOD_S):
            with self._lock:
                if self._stop_reason is None:
                    decision = self.gate.decide(self.now_ns())
                    if decision.stop_reason is not None:
                        self._apply(decision)

    def _operator_live(self, now_ns: int) -> bool:
        return self._operator_rx_ns > 0 and now_ns - self._operator_rx_ns <= self.gate.cmd_timeout_ns

    # -- loop --------------------------------------------------------------------------------

    def _run(self) -> None:
        period = 1.0 / self.config.rate_hz
        period_ns = int(period * 1e9)
        state_every_ns = int(1e9 / self.config.state_hz)
        last_state_ns = -state_every_ns
        fps_t0, fps_n = time.perf_counter(), 0
        if self.config.loop_priority:
            self.counters.loop_priority = realtime_priority(self.config.loop_priority)
        # The camera lives on this thread: GL contexts (the sim) and many SDKs are thread-bound.
        self.camera.start()
        self.started.set()
        ticks = 0
        try:
            self._await_subscriber()
            if self.config.realtime and self.config.freeze_gc:
                gc.collect()
                gc.freeze()
            # The schedule starts now, after the camera's start-up: time spent opening it is not
            # a run of missed ticks.
            next_wall = time.perf_counter()
            while not self._stop.is_set():
                if self.config.max_ticks is not None and ticks >= self.config.max_ticks:
                    if self._encoder is not None:
                        self._encoder.flush()  # the last state counts every frame as sent
                    with self._lock:
                        self._stop_reason = "shutdown"
                        self.drive.stop()
                    self._state_pub.put(self._state().encode())
                    break
                ticks += 1
                self.tick_timing.begin(next_wall)
                self._tick()
                now = self.now_ns()
                if now - last_state_ns >= state_every_ns:
                    last_state_ns = now
                    self._state_pub.put(self._state().encode())
                self.tick_timing.mark("state")
                with self._lock:
                    self.drive.advance(period)
                self._sim_ns += period_ns
                fps_n += 1
                elapsed = time.perf_counter() - fps_t0
                if elapsed >= 1.0:
                    self.counters.fps, fps_t0, fps_n = fps_n / elapsed, time.perf_counter(), 0
                self.tick_timing.mark("step")
                next_wall = self._pace(next_wall, period)
        except Exception:
            log.exception("agent loop failed; stopping the robot")
            with self._lock:
                self._stop_reason = "shutdown"
                self.drive.stop()
            raise
        finally:
            self.tick_timing.close()
            self.camera.close()
            self.finished.set()

    def _await_subscriber(self) -> None:
        """Wait (up to ``wait_for_subscriber_s``) until someone subscribes to the frames."""
        limit = self.config.wait_for_subscriber_s
        if limit <= 0:
            return
        deadline = time.monotonic() + limit
        while not self._stop.is_set() and time.monotonic() < deadline:
            if self._frames_pub.matching_status.matching:
                return
            self._stop.wait(0.005)
        if not self._stop.is_set():
            log.warning("no subscriber for %s within %.1f s; capturing anyway", self.keys.frames, limit)

    def _pace(self, next_wall: float, period: float) -> float:
        """Sleep until the next tick; count the ticks a slow tick made us miss as dropped frames."""
        if not self.config.realtime:
            self.tick_timing.end(0, 0.0)
            if self.config.speed <= 0:
                return time.perf_counter()
            period /= self.config.speed
        next_wall += period
        now = time.perf_counter()
        missed = 0
        if now > next_wall:
            missed = int((now - next_wall) / period)
            if missed and self.config.realtime:
                self.counters.frames_dropped += missed
        if self.config.realtime:
            self.tick_timing.end(missed, max(0.0, now - next_wall) * 1e3)
        next_wall += missed * period
        self._stop.wait(max(0.0, next_wall - time.perf_counter()))
        return next_wall

    def _tick(self) -> None:
        with self._lock:
            applied = self._applied
        try:
            # With encoder threads the camera's own finishing work (the sim's noise model) runs
            # there too, on first read of the images; the loop only renders and ticks.
            frame = self.camera.capture_deferred() if self._encoder is not None else self.camera.capture()
        except (CameraTimeout, DeviceUnavailable) as exc:
            self.tick_timing.mark("capture")
            # No frame this tick (late, or the camera is reconnecting): safety still runs.
            self.counters.frames_dropped += 1
            self.counters.camera_error = str(exc)
            with self._lock:
                self._apply(self.gate.decide(self.now_ns()))
            return
        self.counters.camera_error = None
        self.tick_timing.mark("capture")
        self._publish_frame(frame, applied, self._expert_label())
        self.tick_timing.mark("publish")
        now = self.now_ns()
        if self.autopilot is not None:
            proposal = self.autopilot.propose(frame, now)
            with self._lock:
                # None means the model has no fresh output (still loading, or hung): then
                # autopilot mode stops with "no_model" rather than steering on a stale angle.
                self._autopilot_angular = None if proposal is None else proposal[1]
        if self.source is not None and not self._operator_live(now):
            proposal = self.source.propose(frame, now)
            if proposal is not None:
                linear, angular, mode = proposal
                self._local_seq += 1
                cmd = Command(self._local_seq, now, linear, angular, mode, self.source.name)
                self._offer(cmd, now, operator=False)
        with self._lock:
            self._apply(self.gate.decide(now))
        self.tick_timing.mark("decide")

    def _expert_label(self) -> float | None:
        """The labeler's action for this capture; a failing labeler is logged once and skipped."""
        if self.labeler is None or self._labeler_failed:
            return None
        try:
            return self.labeler.label(self.now_ns())
        except Exception:  # noqa: BLE001 - a label must never stop the robot's loop
            self._labeler_failed = True
            log.exception("the expert labeler failed; frames carry no expert label from now on")
            return None

    def _publish_frame(self, frame: CameraFrame, applied: AppliedCommand, expert: float | None = None) -> None:
        self._frames_issued += 1
        seq = self._frames_issued + self.counters.frames_dropped
        fs = Frameset(
            seq=seq,
            capture_ns=frame.capture_ns if self.config.realtime else self.now_ns(),
            intrinsics=frame.intrinsics,
            applied=applied,
            color_jpeg=b"",
            depth_png=b"",
            expert_angular=expert,
        )
        if self._encoder is not None:
            self._encoder.submit(fs, frame)
            return
        fs = dataclasses.replace(fs, color_jpeg=codec.encode_color(frame.color, self.config.jpeg_quality),
                                 depth_png=codec.encode_depth(frame.depth_mm))
        self.tick_timing.mark("encode")
        self._frames_pub.put(fs.encode())
        self._frame_sent()

    def _frame_sent(self) -> None:
        self.counters.frames_sent += 1

    def _autopilot_status(self) -> dict[str, Any] | None:
        ap = self.autopilot
        if ap is None:
            return None
        info = ap.status() if hasattr(ap, "status") else {}
        return {"name": ap.name, "raw": self._autopilot_angular, **info}

    def _state(self) -> State:
        with self._lock:
            applied, reason = self._applied, self._stop_reason
        status = self.drive.status()
        c = self.counters
        world = self.world.info() if self.world is not None and hasattr(self.world, "info") else None
        return State(
            robot_id=self.config.robot_id,
            stamp_ns=self.now_ns(),
            mode=applied.mode.name.lower(),
            applied=applied.to_dict(),
            pose=list(status.pose) if status.pose is not None else None,
            collisions=status.collisions,
            in_collision=status.in_collision,
            watchdog_ok=reason is None,
            stop_reason=reason,
            fps=round(c.fps, 2),
            frames_sent=c.frames_sent,
            frames_dropped=c.frames_dropped,
            decode_errors=c.decode_errors,
            commands_rejected=self.gate.rejected,
            last_cmd_latency_ms=c.last_cmd_latency_ms,
            world=world,
            extra={
                "source": self.source.name if self.source else None,
                "autopilot": self._autopilot_status(),
                "camera_error": c.camera_error,
                "camera": getattr(self.camera, "stats", None),
                **status.extra,
            },
        )
