"""Teleoperation: the control lease, operator intents, and the 20 Hz command stream.

One operator per robot holds the control lease; every other browser connected to that robot
is a viewer. The first browser to connect to a robot nobody drives gets the lease; after
that, taking over is an explicit ``takeover`` message. Any connected browser may send an
emergency stop: safety does not wait for a lease.

The operator sends intents (left, right, straight, go, stop, or a steering level -3..3).
The server quantizes them to a :class:`Command` and publishes it at once, then resends the
current command at ``command_rate_hz`` so the stream doubles as the agent's heartbeat. It
stops the robot when the operator's socket goes quiet for ``operator_timeout_s`` or closes.
Each intent is acknowledged twice: ``sent`` with the command seq at once, and ``ack`` with
the round-trip time once a frameset or state from the agent shows that seq applied.

Everything here runs on the event loop except :meth:`ControlHub.on_applied`, which is
called on Zenoh threads and only posts to the loop.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from robot_agent.protocol import Command, Mode
from robot_agent.safety import ANGULAR_STEP, LINEAR_SPEED, MAX_LEVEL

log = logging.getLogger(__name__)

LEVELS = tuple(range(-MAX_LEVEL, MAX_LEVEL + 1))  # steering level indices; positive turns left (counter-clockwise)
STOP_TAIL_S = 1.0  # keep sending STOP this long after the last operator left
MAX_PENDING = 64

KEY_BINDINGS: tuple[tuple[str, tuple[str, ...], str], ...] = (
    ("left", ("ArrowLeft", "KeyA"), "step steering left"),
    ("right", ("ArrowRight", "KeyD"), "step steering right"),
    ("go", ("ArrowUp", "KeyW"), "go"),
    ("stop", ("ArrowDown", "KeyS"), "stop"),
    ("straight", ("KeyX",), "straight"),
    ("estop", ("Space",), "emergency stop"),
)
"""The operator's keyboard: (intent, ``KeyboardEvent.code`` values, what it does). The Drive page
reads it from ``/api/steering``; ``left`` and ``right`` repeat while held, the others do not."""

Send = Callable[[dict[str, Any]], None]  # non-blocking: the socket's writer task drains it


def level_to_twist(level: int, going: bool, autopilot: bool = False) -> tuple[float, float, Mode]:
    """The (linear, angular, mode) of a steering level; stopped means STOP and zeros.

    In autopilot the agent steers from its model; the command is then only the heartbeat
    that keeps it allowed to drive, so its angular velocity is 0.
    """
    if not going:
        return 0.0, 0.0, Mode.STOP
    if autopilot:
        return LINEAR_SPEED, 0.0, Mode.AUTOPILOT
    return LINEAR_SPEED, round(level * ANGULAR_STEP, 6), Mode.TELEOP


def clamp_level(level: int) -> int:
    return max(LEVELS[0], min(LEVELS[-1], int(level)))


@dataclass(eq=False)
class Client:
    """One control WebSocket."""

    id: int
    name: str
    send: Send
    last_heard: float = field(default_factory=time.monotonic)
    can_drive: bool = True  # False for a signed-in viewer: watch and e-stop only


@dataclass
class Channel:
    """The control state of one robot."""

    robot_id: str
    clients: dict[int, Client] = field(default_factory=dict)
    holder: Client | None = None
    level: int = 0
    going: bool = False
    autopilot: bool = False
    stop_reason: str | None = "idle"
    last_sent: Command | None = None
    released_at: float | None = None
    pending: dict[int, tuple[int | None, int, Client]] = field(default_factory=dict)
    last_applied_seq: int = -1
    holder_cid: int = 0  # the operator's last intent applied here: lets its UI drop stale echoes

    def snapshot(self) -> dict[str, Any]:
        lin, ang, mode = level_to_twist(self.level, self.going, self.autopilot)
        return {
            "type": "control",
            "robot_id": self.robot_id,
            "level": self.level,
            "going": self.going,
            "autopilot": self.autopilot,
            "linear": lin,
            "angular": ang,
            "mode": mode.name.lower(),
            "stop_reason": self.stop_reason,
            "seq": None if self.last_sent is None else self.last_sent.seq,
            "operator": None if self.holder is None else self.holder.name,
            "operator_cid": self.holder_cid,
            "viewers": len(self.clients),
        }


class ControlHub:
    """All robots' control channels and the resend/watchdog loop."""

    def __init__(self, publish: Callable[[str, Command], None], rate_hz: float = 20.0,
                 operator_timeout_s: float = 0.5, sender: str = "steerlab-server",
                 known: Callable[[str], bool] | None = None) -> None:
        """``known(robot_id)`` says whether a robot has shown itself; a channel for any other id
        lives only while a socket is joined to it, so made-up ids cannot grow the hub."""
        self._publish = publish
        self._known = known or (lambda _rid: True)
        self.period = 1.0 / rate_hz
        self.operator_timeout_s = operator_timeout_s
        self.sender = sender
        self.channels: dict[str, Channel] = {}
        self._seq = itertools.count(1)
        self._ids = itertools.count(1)
        self._task: asyncio.Task[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._task = asyncio.create_task(self._run(), name="control-loop")

    async def close(self) -> None:
        """Stop every robot we were driving, then end the loop."""
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        for ch in self.channels.values():
            if ch.going or ch.holder is not None or ch.released_at is not None:
                ch.going, ch.stop_reason = False, "server_shutdown"
                self._send(ch)

    def channel(self, robot_id: str) -> Channel:
        ch = self.channels.get(robot_id)
        if ch is None:
            ch = self.channels[robot_id] = Channel(robot_id)
        return ch

    def _prune(self, ch: Channel) -> None:
        """Forget the channel of a robot that never showed itself once nobody uses it."""
        if not ch.clients and ch.holder is None and not self._known(ch.robot_id):
            self.channels.pop(ch.robot_id, None)

    # -- clients -----------------------------------------------------------------------------

    def join(self, robot_id: str, name: str, send: Send, can_drive: bool = True) -> Client:
        """Register a control socket; it gets the lease if nobody holds it and it may drive."""
        ch = self.channel(robot_id)
        client = Client(next(self._ids), name[:32] or "operator", send, can_drive=can_drive)
        ch.clients[client.id] = client
        if ch.holder is None and can_drive:
            ch.holder, ch.released_at, ch.holder_cid = client, None, 0
        self._tell_roles(ch)
        self._post(client, ch.snapshot())
        return client

    def leave(self, robot_id: str, client: Client) -> None:
        """The socket closed: if it was the operator, stop the robot at once."""
        ch = self.channel(robot_id)
        ch.clients.pop(client.id, None)
        ch.pending = {s: p for s, p in ch.pending.items() if p[2] is not client}
        if ch.holder is client:
            ch.holder, ch.released_at = None, time.monotonic()
            self._stop(ch, "operator_left")
        self._tell_roles(ch)
        self._broadcast(ch, ch.snapshot())
        self._prune(ch)

    def handle(self, robot_id: str, client: Client, msg: dict[str, Any]) -> None:
        """Apply one message from a control socket. Every message counts as a heartbeat."""
        ch = self.channel(robot_id)
        client.last_heard = time.monotonic()
        kind = msg.get("type")
        if kind == "ping":
            self._post(client, {"type": "pong", "t": msg.get("t"), "server_ns": time.time_ns()})
        elif kind == "estop":
            self.estop(robot_id)
        elif kind in ("takeover", "intent", "release") and not client.can_drive:
            self._post(client, {"type": "error", "cid": msg.get("cid") if isinstance(msg.get("cid"), int) else None,
                                "message": "viewer role: you can watch and e-stop, not drive"})
        elif kind == "takeover":
            if ch.holder is not client:
                previous = ch.holder
                ch.holder, ch.released_at, ch.holder_cid = client, None, 0
                self._stop(ch, "takeover")
                log.info("%s took over %s from %s", client.name, robot_id, previous.name if previous else None)
                self._tell_roles(ch)
                self._broadcast(ch, ch.snapshot())
        elif kind == "release":
            if ch.holder is client:
                ch.holder, ch.released_at = None, time.monotonic()
                self._stop(ch, "released")
                self._tell_roles(ch)
                self._broadcast(ch, ch.snapshot())
        elif kind == "intent":
            if ch.holder is not client:
                self._post(client, {"type": "error", "cid": msg.get("cid"),
                                               "message": "viewer: take over to drive"})
                return
            if not self._apply_intent(ch, msg):
                self._post(client, {"type": "error", "cid": msg.get("cid"),
                                               "message": f"unknown intent {msg.get('intent')!r}"})
                return
            cid = msg.get("cid")
            if isinstance(cid, int):
                ch.holder_cid = cid
            cmd = self._send(ch)
            self._track(ch, cmd, cid, client)
            self._post(client, {"type": "sent", "cid": cid, "seq": cmd.seq})
            self._broadcast(ch, ch.snapshot())
        else:
            self._post(client, {"type": "error", "message": f"unknown message type {str(kind)[:64]!r}"})

    def estop(self, robot_id: str, reason: str = "estop") -> dict[str, Any]:
        """Stop the robot now, whoever holds the lease (REST and socket e-stop). A robot that
        never showed itself gets one STOP, and no channel."""
        ch = self.channels.get(robot_id)
        if ch is None and not self._known(robot_id):
            ch = Channel(robot_id, going=False, stop_reason=reason)
            self._send(ch)
            return ch.snapshot()
        ch = self.channel(robot_id)
        ch.going, ch.autopilot, ch.stop_reason = False, False, reason
        self._send(ch)
        if ch.holder is None:
            ch.released_at = time.monotonic()  # keep repeating STOP for a moment
        self._broadcast(ch, ch.snapshot())
        return ch.snapshot()

    def _apply_intent(self, ch: Channel, msg: dict[str, Any]) -> bool:
        intent = msg.get("intent")
        if intent == "autopilot":
            ch.autopilot, ch.going, ch.stop_reason = True, True, None
            return True
        if intent not in ("left", "right", "straight", "level", "go", "stop", "teleop"):
            return False
        ch.autopilot = False  # any steering intent is a take-over
        if intent == "teleop":
            pass
        elif intent == "left":
            ch.level = clamp_level(ch.level + 1)
        elif intent == "right":
            ch.level = clamp_level(ch.level - 1)
        elif intent == "straight":
            ch.level = 0
        elif intent == "level":
            try:
                ch.level = clamp_level(int(msg.get("level", 0)))
            except (TypeError, ValueError, OverflowError):  # e.g. a level of 1e999 (inf)
                return False
        elif intent == "go":
            ch.going, ch.stop_reason = True, None
        elif intent == "stop":
            ch.going, ch.stop_reason = False, "operator"
        else:
            return False
        return True

    # -- commands ----------------------------------------------------------------------------

    def _stop(self, ch: Channel, reason: str) -> None:
        was = ch.going
        ch.going, ch.autopilot, ch.stop_reason = False, False, reason
        if was or ch.last_sent is None or ch.last_sent.mode != Mode.STOP:
            self._send(ch)

    def _send(self, ch: Channel) -> Command:
        lin, ang, mode = level_to_twist(ch.level, ch.going, ch.autopilot)
        sender = self.sender if ch.holder is None else f"{self.sender}/{ch.holder.name}"
        sender = sender.encode("utf-8")[:64].decode("utf-8", "ignore")  # the wire allows 64 bytes
        cmd = Command(next(self._seq), time.time_ns(), lin, ang, mode, sender)
        ch.last_sent = cmd
        try:
            self._publish(ch.robot_id, cmd)
        except Exception:  # noqa: BLE001 - a Zenoh hiccup must not kill the control loop
            log.exception("publishing a command to %s failed", ch.robot_id)
        return cmd

    def _track(self, ch: Channel, cmd: Command, cid: Any, client: Client) -> None:
        ch.pending[cmd.seq] = (cid if isinstance(cid, int) else None, time.monotonic_ns(), client)
        while len(ch.pending) > MAX_PENDING:
            ch.pending.pop(min(ch.pending))

    def on_applied(self, robot_id: str, seq: int, source: str) -> None:
        """The agent reports it applies command ``seq`` (Zenoh thread): post acks to the loop."""
        ch = self.channels.get(robot_id)
        if ch is None or seq <= ch.last_applied_seq or self._loop is None:
            return
        ch.last_applied_seq = seq
        if not ch.pending or min(ch.pending) > seq:
            return
        try:
            self._loop.call_soon_threadsafe(self._ack, ch, seq, source, time.monotonic_ns())
        except RuntimeError:
            pass

    def _ack(self, ch: Channel, seq: int, source: str, seen_ns: int) -> None:
        for s in sorted(p for p in ch.pending if p <= seq):
            cid, sent_ns, client = ch.pending.pop(s)
            rtt = (seen_ns - sent_ns) / 1e6
            self._post(client, {"type": "ack", "cid": cid, "seq": s, "applied_seq": seq,
                                "rtt_ms": round(rtt, 2), "via": source})

    async def _run(self) -> None:
        """Resend the current command every period; enforce the operator watchdog."""
        next_t = time.monotonic()
        while True:
            next_t += self.period
            try:
                self._tick(time.monotonic())
            except Exception:  # noqa: BLE001 - the loop is the heartbeat: it must keep beating
                log.exception("control tick failed")
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
            if time.monotonic() - next_t > 1.0:
                next_t = time.monotonic()  # we fell far behind (suspended?): do not burst

    def _tick(self, now: float) -> None:
        for ch in list(self.channels.values()):
            holder = ch.holder
            if holder is not None and ch.going and now - holder.last_heard > self.operator_timeout_s:
                log.warning("operator %s of %s went quiet: stopping", holder.name, ch.robot_id)
                self._stop(ch, "operator_quiet")
                self._broadcast(ch, ch.snapshot())
                continue
            tail = ch.released_at is not None and now - ch.released_at < STOP_TAIL_S
            if holder is not None or tail:
                self._send(ch)
            elif ch.released_at is not None:
                ch.released_at = None
            if ch.released_at is None:
                self._prune(ch)

    # -- messaging ---------------------------------------------------------------------------

    def _tell_roles(self, ch: Channel) -> None:
        for c in list(ch.clients.values()):
            role = "operator" if ch.holder is c else "viewer"
            self._post(c, {"type": "role", "role": role, "client_id": c.id,
                                      "operator": None if ch.holder is None else ch.holder.name})

    def _broadcast(self, ch: Channel, msg: dict[str, Any]) -> None:
        for c in list(ch.clients.values()):
            self._post(c, msg)

    def _post(self, client: Client, msg: dict[str, Any]) -> None:
        try:
            client.send(msg)
        except Exception:  # noqa: BLE001 - the socket's own loop notices and leaves
            log.debug("send to control client %s failed", client.id, exc_info=True)

    def on_state(self, robot_id: str, state: Any) -> None:
        """A State arrived (Zenoh thread): ack what it shows applied, push it to the sockets."""
        seq = state.applied.get("seq") if isinstance(state.applied, dict) else None
        if isinstance(seq, int):
            self.on_applied(robot_id, seq, "state")
        ch = self.channels.get(robot_id)
        if ch is None or not ch.clients or self._loop is None:
            return
        from dataclasses import asdict

        msg = {"type": "state", "state": asdict(state), "received_ns": time.time_ns()}
        try:
            self._loop.call_soon_threadsafe(self._broadcast, ch, msg)
        except RuntimeError:
            pass

    def status(self, robot_id: str) -> dict[str, Any]:
        ch = self.channels.get(robot_id)
        return (ch or Channel(robot_id)).snapshot()
