"""Unattended collection: the sim expert drives, the recorder records, no browser needed.

:func:`collect` runs everything in one process but over the real wire: a Zenoh listener
(the server's side) and a simulated agent connected to it on a free loopback port. The
agent's framesets and states are decoded and handed to the same :class:`RecordingManager`
the server uses, so a collected session is indistinguishable from one a person drove.

Faster than real time a collection is deterministic: the recording is open before the
agent's first tick, the agent waits for the subscriber before capturing frame 1, captures
exactly ``seconds * rate_hz`` frames, and nothing is dropped on the way (the agent's frames
publisher blocks, and the subscriber waits for room in the recorder's queue). So the same
world, seed and length give the same frames and labels on every run.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from robot_agent.protocol import Frameset, Keys, ProtocolError, State
from server.recording.manager import RecordingManager

log = logging.getLogger(__name__)

# (camera, drive, world, command source) for a config: the sim with its expert by default.
SimBuilder = Callable[["CollectConfig"], tuple[Any, Any, Any, Any]]
Progress = Callable[[dict[str, Any]], None]


@dataclass
class CollectConfig:
    """What to collect. ``speed`` paces the sim: 1 is real time, 0 as fast as the CPU allows."""

    seconds: float
    world: str = "office"
    seed: int = 0
    robot_id: str = "sim1"
    speed: float = 0.0
    rate_hz: float = 30.0
    reaction_delay_s: float = 0.25
    expert_noise: float = 0.1
    operator: str = "expert"
    expert_view: str = "full"
    """What the expert perceives: ``full`` (privileged) or ``camera`` (see robot_agent.sim.expert)."""


class RobotSubscriber:
    """The server's side of the wire for one robot: decode framesets and states, feed the recorder.

    Like the server's bridge it decodes on the Zenoh callback thread, counts what it cannot
    decode, and hands off without blocking.
    """

    def __init__(self, zenoh_settings: Any, robot_id: str, recorder: RecordingManager, backpressure: bool = False) -> None:
        self.keys = Keys(robot_id)
        self.backpressure = backpressure
        self.zenoh_settings = zenoh_settings
        self.recorder = recorder
        # Frames and states stamped after this (the agent's clock) are not fed to the recorder:
        # an episode ends at a tick while the agent may tick on until it is stopped.
        self.until_ns: int | None = None
        self.last_capture_ns = -1
        self._seen = threading.Condition()
        self.frames = 0
        self.decode_errors = 0
        self.first_frame = threading.Event()
        self._session: Any = None
        self._subs: list[Any] = []

    def start(self) -> None:
        self._session = self.zenoh_settings.open()
        self.attach(self._session)

    def attach(self, session: Any) -> None:
        """Subscribe on an open session that someone else owns (e.g. the agent's own, in-process:
        Zenoh delivers its publications to its local subscribers, nothing crosses a socket)."""
        self._subs = [
            session.declare_subscriber(self.keys.frames, self._on_frames),
            session.declare_subscriber(self.keys.state, self._on_state),
        ]

    def _on_frames(self, sample: Any) -> None:
        received_ns = time.time_ns()
        try:
            fs = Frameset.decode(sample.payload.to_bytes())
        except ProtocolError as exc:
            self.decode_errors += 1
            log.warning("undecodable frameset: %s", exc)
            return
        if self.until_ns is not None and fs.capture_ns > self.until_ns:
            return
        self.frames += 1
        if self.backpressure and not self.recorder.wait_for_room(self.keys.robot_id):
            log.warning("recorder queue still full after 10 s; frame %d may overflow", fs.seq)
        self.recorder.on_frameset(self.keys.robot_id, fs, received_ns)
        self.first_frame.set()
        with self._seen:
            self.last_capture_ns = max(self.last_capture_ns, fs.capture_ns)
            self._seen.notify_all()

    def wait_for_capture(self, capture_ns: int, timeout_s: float = 10.0) -> bool:
        """Block until a frame captured at or after ``capture_ns`` has been handed to the recorder."""
        with self._seen:
            return self._seen.wait_for(lambda: self.last_capture_ns >= capture_ns, timeout_s)

    def _on_state(self, sample: Any) -> None:
        try:
            st = State.decode(sample.payload.to_bytes())
        except ProtocolError as exc:
            self.decode_errors += 1
            log.warning("undecodable state: %s", exc)
            return
        if self.until_ns is not None and st.stamp_ns > self.until_ns:
            return
        self.recorder.on_state(self.keys.robot_id, st)

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - closing must go on
                pass
        self._subs = []
        if self._session is not None:
            self._session.close()
            self._session = None


def build_sim_with_expert(cfg: CollectConfig) -> tuple[Any, Any, Any, Any]:
    """The MuJoCo world of ``cfg`` and its privileged-geometry expert as the command source."""
    from robot_agent.sim import build_sim
    from robot_agent.sim.expert import ExpertDriver
    from robot_agent.sources import ExpertSource

    camera, drive, world = build_sim(cfg.world, cfg.seed, realtime=cfg.speed == 1.0, camera_hz=cfg.rate_hz)
    expert = ExpertDriver(world, reaction_delay_s=cfg.reaction_delay_s, noise=cfg.expert_noise, seed=cfg.seed,
                          view=cfg.expert_view)
    return camera, drive, world, ExpertSource(expert)


def collect(
    recorder: RecordingManager,
    cfg: CollectConfig,
    stop: threading.Event | None = None,
    progress: Progress | None = None,
    build: SimBuilder = build_sim_with_expert,
    first_frame_timeout_s: float = 60.0,
) -> dict[str, Any] | None:
    """Record one session of ``cfg.seconds`` of sim time; return the session's catalog row.

    ``stop`` ends it early (the CLI sets it on SIGINT/SIGTERM); the session is still closed
    cleanly (None if it was stopped before recording began). ``progress`` gets the recorder's status about four times a second.
    """
    from robot_agent.agent import Agent, AgentConfig
    from robot_agent.zenoh_config import connector, free_tcp_endpoint, listener

    stop = stop or threading.Event()
    endpoint = free_tcp_endpoint()
    offline = cfg.speed != 1.0
    sub = RobotSubscriber(listener(endpoint), cfg.robot_id, recorder, backpressure=offline)
    sub.start()
    agent = None
    try:
        camera, drive, world, source = build(cfg)
        n_frames = max(1, round(cfg.seconds * cfg.rate_hz))
        config = AgentConfig(
            robot_id=cfg.robot_id, rate_hz=cfg.rate_hz, autodrive=True, realtime=not offline, speed=cfg.speed,
            max_ticks=n_frames if offline else None, wait_for_subscriber_s=first_frame_timeout_s if offline else 0.0,
        )  # fmt: skip
        labeler = source if hasattr(source, "label") else None
        agent = Agent(config, camera=camera, drive=drive, zenoh=connector(endpoint), world=world, source=source,
                      labeler=labeler)
        meta = {
            "operator": cfg.operator, "world": cfg.world, "seed": cfg.seed, "speed": cfg.speed,
            "rate_hz": cfg.rate_hz, "expert_noise": cfg.expert_noise, "reaction_delay_s": cfg.reaction_delay_s,
            "expert_view": cfg.expert_view, "collector": "steerlab sessions record", "frames_planned": n_frames if offline else None,
        }  # fmt: skip
        if offline:
            # Open the recording first: the agent captures frame 1 only once our subscriber is
            # matched, and every frame from there on belongs to this session.
            recorder.start(cfg.robot_id, meta)
            agent.start()
        else:
            agent.start()
            # In real time, record from the first frame that arrives: earlier ones were
            # published before the agent's session learnt of our subscriber.
            if not _wait(sub.first_frame, stop, first_frame_timeout_s):
                if stop.is_set():
                    return None
                raise RuntimeError(f"no frames from the agent within {first_frame_timeout_s:g} s")
            recorder.start(cfg.robot_id, meta)
        try:
            while not stop.wait(0.25):
                st = recorder.status(cfg.robot_id) or {}
                if progress:
                    progress(st)
                if st.get("error") is not None:
                    break
                if offline and agent.finished.is_set():
                    # The last frames may still be on the wire: wait for them (bounded).
                    deadline = time.monotonic() + 10.0
                    while sub.frames < n_frames and time.monotonic() < deadline and not stop.wait(0.02):
                        pass
                    if sub.frames < n_frames:
                        log.warning("received %d of the %d frames the agent captured", sub.frames, n_frames)
                    break
                if not offline and st.get("duration_s", 0.0) >= cfg.seconds:
                    break
        finally:
            # Stop recording while the agent still runs: frames after this belong to no session.
            summary = recorder.stop(cfg.robot_id)
        return summary
    finally:
        if agent is not None:
            try:
                agent.stop()
            except Exception:  # the session is already safe on disk; don't lose its summary
                log.exception("stopping the sim agent failed")
        sub.close()


def _wait(event: threading.Event, stop: threading.Event, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not event.wait(0.1):
        if stop.is_set() or time.monotonic() > deadline:
            return False
    return True
