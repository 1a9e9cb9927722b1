"""The Zenoh <-> asyncio bridge: agents' framesets and states in, commands out.

Zenoh calls our callbacks on its own threads. Each callback decodes, counts, and hands off at
once and never waits on anything slow:

- to the recorder (``on_frameset``/``on_state``, which must never block),
- to a :class:`LatestFrame` slot per robot that live viewers read; it keeps only the newest
  frameset, so a slow browser drops frames instead of building a queue,
- to listeners registered by the control loop (command acks), which themselves only post to
  the event loop with ``call_soon_threadsafe``.

Decode errors are counted per key and logged (rate-limited), never raised. Agents are
discovered by their liveliness tokens (``ALL_ALIVE``, with history so that agents already
running when the server starts are found).
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from robot_agent.protocol import (
    ALL_ALIVE,
    ALL_FRAMES,
    ALL_STATE,
    Command,
    Frameset,
    Keys,
    ProtocolError,
    State,
    robot_id_from_key,
)
from server.link.topology import Topology

log = logging.getLogger(__name__)

FrameListener = Callable[[str, Frameset, int], None]
StateListener = Callable[[str, State], None]
CommandListener = Callable[[str, Command], None]


class LatestFrame:
    """A one-element slot holding the newest frameset of a robot; readers may miss frames.

    ``put`` runs on a Zenoh thread; waiters are asyncio events woken through the loop.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.frame: Frameset | None = None
        self.received_ns = 0
        self.version = 0
        self._waiters: set[asyncio.Event] = set()
        self._loop: asyncio.AbstractEventLoop | None = None

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def put(self, fs: Frameset, received_ns: int) -> None:
        with self._lock:
            self.frame, self.received_ns = fs, received_ns
            self.version += 1
            loop = self._loop
        if loop is not None and self._waiters:
            _post(loop, self._wake)

    def _wake(self) -> None:
        for ev in self._waiters:
            ev.set()

    def get(self) -> tuple[int, Frameset | None, int]:
        """(version, frameset, received_ns) of the newest frame."""
        with self._lock:
            return self.version, self.frame, self.received_ns

    def register(self) -> asyncio.Event:
        """An event set whenever a newer frame arrives (call on the event loop)."""
        ev = asyncio.Event()
        self._waiters.add(ev)
        return ev

    def unregister(self, ev: asyncio.Event) -> None:
        self._waiters.discard(ev)


@dataclass
class Robot:
    """What the server knows of one agent."""

    robot_id: str
    alive: bool = False
    first_seen: float = field(default_factory=time.time)
    last_seen: float = field(default_factory=time.time)
    alive_since: float | None = None
    state: State | None = None
    state_received: float | None = None
    frames: int = 0
    latest: LatestFrame = field(default_factory=LatestFrame)

    def to_dict(self) -> dict[str, Any]:
        from dataclasses import asdict

        _, fs, received_ns = self.latest.get()
        return {
            "robot_id": self.robot_id,
            "alive": self.alive,
            "first_seen": self.first_seen,
            "last_seen": self.last_seen,
            "alive_since": self.alive_since,
            "frames": self.frames,
            "last_frame": None
            if fs is None
            else {"seq": fs.seq, "capture_ns": fs.capture_ns, "received_ns": received_ns,
                  "width": fs.intrinsics.width, "height": fs.intrinsics.height, "applied": fs.applied.to_dict()},
            "state": None if self.state is None else {k: v for k, v in asdict(self.state).items() if not k.startswith("_")},
            "state_age_s": None if self.state_received is None else round(time.time() - self.state_received, 3),
        }


class ZenohBridge:
    """Owns the server's Zenoh session: subscriptions, robot registry, command publishers."""

    def __init__(self, zenoh_settings: Any, topology: Topology, recorder: Any = None) -> None:
        self._zsettings = zenoh_settings
        self.topology = topology
        self.recorder = recorder
        self.session: Any = None
        self._lock = threading.Lock()
        self.robots: dict[str, Robot] = {}
        self._publishers: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._frame_listeners: list[FrameListener] = []
        self._state_listeners: list[StateListener] = []
        self._command_listeners: list[CommandListener] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self.decode_errors = 0
        self._last_error_log = 0.0
        self._changed = threading.Condition()

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """Open the session and declare subscribers. Call from the event loop's thread."""
        import zenoh

        self._loop = loop
        self.session = self._zsettings.open()
        self._subs = [
            self.session.declare_subscriber(ALL_FRAMES, self._on_frames),
            self.session.declare_subscriber(ALL_STATE, self._on_state),
            self.session.liveliness().declare_subscriber(ALL_ALIVE, self._on_alive, history=True),
        ]
        self._zenoh = zenoh

    def close(self) -> None:
        """Undeclare everything and close the session (safe to call twice)."""
        for sub in self._subs:
            _quietly(sub.undeclare)
        self._subs = []
        with self._lock:
            pubs, self._publishers = list(self._publishers.values()), {}
        for pub in pubs:
            _quietly(pub.undeclare)
        if self.session is not None:
            _quietly(self.session.close)
            self.session = None

    def add_frame_listener(self, fn: FrameListener) -> None:
        """Call ``fn(robot_id, frameset, received_ns)`` on the Zenoh thread; it must not block."""
        self._frame_listeners.append(fn)

    def add_state_listener(self, fn: StateListener) -> None:
        """Call ``fn(robot_id, state)`` on the Zenoh thread; it must not block."""
        self._state_listeners.append(fn)

    def add_command_listener(self, fn: CommandListener) -> None:
        """Call ``fn(robot_id, command)`` after each command sent; it must not block."""
        self._command_listeners.append(fn)

    # -- robots ------------------------------------------------------------------------------

    def robot(self, robot_id: str, create: bool = True) -> Robot | None:
        with self._lock:
            r = self.robots.get(robot_id)
            if r is None and create:
                r = self.robots[robot_id] = Robot(robot_id)
                if self._loop is not None:
                    r.latest.bind(self._loop)
            return r

    def list_robots(self) -> list[Robot]:
        """Robots that have shown themselves (token, state or frames), by id; a viewer
        waiting on a robot id that never appeared does not make it a robot."""
        with self._lock:
            seen = [r for r in self.robots.values() if r.alive or r.alive_since or r.state is not None or r.frames]
            return sorted(seen, key=lambda r: r.robot_id)

    # -- outgoing ----------------------------------------------------------------------------

    def send_command(self, robot_id: str, cmd: Command) -> None:
        """Publish ``cmd`` to the robot: REAL_TIME priority, express, congestion control DROP."""
        if self.session is None:
            return
        with self._lock:
            pub = self._publishers.get(robot_id)
            if pub is None:
                z = self._zenoh
                pub = self._publishers[robot_id] = self.session.declare_publisher(
                    Keys(robot_id).cmd,
                    priority=z.Priority.REAL_TIME,
                    express=True,
                    congestion_control=z.CongestionControl.DROP,
                )
        payload = cmd.encode()
        pub.put(payload)
        self.topology.sent(Keys(robot_id).cmd, robot_id, "cmd", len(payload))
        if self.recorder is not None:
            _guard(self.recorder.on_command_sent, robot_id, cmd)
        for fn in self._command_listeners:
            _guard(fn, robot_id, cmd)

    # -- Zenoh callbacks (Zenoh threads) -----------------------------------------------------

    def _bad(self, key: str, robot_id: str | None, kind: str, exc: Exception) -> None:
        self.decode_errors += 1
        self.topology.decode_error(key, robot_id, kind)
        now = time.monotonic()
        if now - self._last_error_log > 5.0:
            self._last_error_log = now
            log.warning("dropped undecodable %s on %s: %s (%d so far)", kind, key, exc, self.decode_errors)
        self._notify()

    def _decode(self, sample: Any, kind: str, decoder: Callable[[bytes], Any]) -> tuple[str, str, int, Any] | None:
        """(key, robot id, payload size, message) of a sample, or None after counting why not."""
        key = str(sample.key_expr)
        try:
            robot_id = robot_id_from_key(key)
        except ValueError as exc:
            self._bad(key, None, kind, exc)
            return None
        payload = sample.payload.to_bytes()
        try:
            return key, robot_id, len(payload), decoder(payload)
        except ProtocolError as exc:
            self._bad(key, robot_id, kind, exc)
            return None

    def _on_frames(self, sample: Any) -> None:
        received_ns = time.time_ns()
        got = self._decode(sample, "frames", Frameset.decode)
        if got is None:
            return
        key, robot_id, size, fs = got
        self.topology.received(key, robot_id, "frames", size, fs.seq)
        if self.recorder is not None:
            _guard(self.recorder.on_frameset, robot_id, fs, received_ns)
        robot = self.robot(robot_id)
        assert robot is not None
        robot.frames += 1
        robot.last_seen = time.time()
        robot.latest.put(fs, received_ns)
        for fn in self._frame_listeners:
            _guard(fn, robot_id, fs, received_ns)

    def _on_state(self, sample: Any) -> None:
        got = self._decode(sample, "state", State.decode)
        if got is None:
            return
        key, robot_id, size, st = got
        self.topology.received(key, robot_id, "state", size)
        robot = self.robot(robot_id)
        assert robot is not None
        robot.state, robot.state_received = st, time.time()
        robot.last_seen = robot.state_received
        if self.recorder is not None:
            _guard(self.recorder.on_state, robot_id, st)
        for fn in self._state_listeners:
            _guard(fn, robot_id, st)
        self._notify()

    def _on_alive(self, sample: Any) -> None:
        key = str(sample.key_expr)
        try:
            robot_id = robot_id_from_key(key)
        except ValueError:
            log.warning("ignoring liveliness token on foreign key %s", key)
            return
        robot = self.robot(robot_id)
        assert robot is not None
        alive = sample.kind == self._zenoh.SampleKind.PUT
        robot.alive = alive
        robot.last_seen = time.time()
        if alive:
            robot.alive_since = robot.last_seen
        log.info("agent %s %s", robot_id, "joined" if alive else "left")
        self._notify()

    def _notify(self) -> None:
        with self._changed:
            self._changed.notify_all()

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Block (any thread but the event loop's) until ``predicate()`` holds, re-checked when
        a robot joins, leaves or reports state and on decode errors; return whether it did
        within ``timeout`` seconds."""
        with self._changed:
            return self._changed.wait_for(predicate, timeout)


def _post(loop: asyncio.AbstractEventLoop, fn: Callable[[], Any]) -> None:
    """Schedule ``fn`` on ``loop`` from another thread; a closed loop (shutdown) is ignored."""
    try:
        loop.call_soon_threadsafe(fn)
    except RuntimeError:
        pass


def _guard(fn: Callable[..., Any], *args: Any) -> None:
    """Run a hand-off callback; a bug in one consumer must not break the others."""
    try:
        fn(*args)
    except Exception:  # noqa: BLE001 - logged, and the Zenoh thread must survive
        log.exception("consumer %r failed", fn)


def _quietly(fn: Callable[[], Any]) -> None:
    try:
        fn()
    except Exception:  # noqa: BLE001 - best effort during shutdown
        log.debug("close step failed", exc_info=True)
