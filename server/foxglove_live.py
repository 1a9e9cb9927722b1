"""The live streams as Foxglove channels: the recorded ROS 2 topics, served by foxglove-sdk.

:class:`FoxgloveLive` owns one ``foxglove-sdk`` WebSocket server, bound to 127.0.0.1 only,
with a context of its own. Every robot gets one channel per live topic, with the topic name,
ROS 2 schema (``ros2msg``) and CDR encoding of the recording (:mod:`server.recording.ros2msgs`
builds the messages for both), and ``{"robot_id": ...}`` in the channel's metadata so that
:mod:`server.routes.foxglove_relay` can show each Foxglove user one robot.

The SDK's server cannot check a token when a client connects, so users never reach it
directly: they connect to ``/ws/foxglove/<robot>`` on the steerlab server, which signs them
in like every other socket and relays to this one (see docs/server.md).

The bridge's callbacks (Zenoh threads) only put work on a small bounded queue; one thread
encodes and logs it. A message is encoded only while some client subscribes to its channel
(``Channel.has_sinks``); depth is decoded only then. When the queue is full the newest item
is dropped and counted: a live view skips frames, it never falls behind.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Any, Callable

from robot_agent.protocol import Command, Frameset, State
from server.recording import ros2msgs as m

log = logging.getLogger(__name__)

HOST = "127.0.0.1"
# Subprotocols of the Foxglove WebSocket protocol: the SDK speaks ``foxglove.sdk.v1``, which is
# ``foxglove.websocket.v1`` renamed (the messages are the same); older clients ask for the latter.
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
UPSTREAM_SUBPROTOCOL = "foxglove.sdk.v1"
ROBOT_KEY = "robot_id"
QUEUE_SIZE = 16  # frames, states and commands waiting to be encoded
BACKLOG = 64  # messages the SDK holds per client before it drops the oldest (about 8 frames)
TF_PERIOD_S = 1.0  # /tf_static again every second, for clients that subscribe later

LIVE_TOPICS = (m.TOPIC_COLOR, m.TOPIC_DEPTH, m.TOPIC_INFO, m.TOPIC_DEPTH_INFO, m.TOPIC_TF_STATIC, m.TOPIC_FRAME,
               m.TOPIC_APPLIED, m.TOPIC_SENT, m.TOPIC_STATE)


class _RobotChannels:
    """One robot's channels, by topic, and when its ``/tf_static`` went out last."""

    def __init__(self, robot_id: str, context: Any) -> None:
        import foxglove

        self.channels: dict[str, Any] = {}
        for topic in LIVE_TOPICS:
            type_name = m.TOPICS[topic]
            schema = foxglove.Schema(name=type_name, encoding="ros2msg", data=m.MSGDEFS[type_name].encode())
            self.channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="cdr", context=context,
                                                    metadata={ROBOT_KEY: robot_id})
        self.tf_sent = 0.0

    def close(self) -> None:
        for ch in self.channels.values():
            ch.close()


class FoxgloveLive:
    """A foxglove-sdk server on ``127.0.0.1:port`` (0: any free port) fed from the bridge."""

    def __init__(self, port: int = 0, backlog: int = BACKLOG, queue_size: int = QUEUE_SIZE) -> None:
        self._want_port = port
        self._backlog = backlog
        self._queue: queue.Queue[tuple[str, str, Any] | None] = queue.Queue(maxsize=queue_size)
        self._lock = threading.Lock()
        self._robots: dict[str, _RobotChannels] = {}
        self._encoders: dict[str, Callable[[dict[str, Any]], bytes]] = {}
        self._thread: threading.Thread | None = None
        self._context: Any = None
        self.server: Any = None
        self.dropped = 0
        self.logged = 0

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> "FoxgloveLive":
        """Start the SDK server and the encoding thread."""
        import foxglove

        from robot_agent import software_version

        self._context = foxglove.Context()
        self.server = foxglove.start_server(name=f"steerlab {software_version()}", host=HOST, port=self._want_port,
                                            context=self._context, message_backlog_size=self._backlog)
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()
        log.info("Foxglove live: SDK server on %s:%d (relayed at /ws/foxglove/<robot>)", HOST, self.port)
        return self

    @property
    def port(self) -> int:
        """The SDK server's loopback port."""
        return int(self.server.port) if self.server is not None else 0

    def close(self) -> None:
        """Stop the thread, close the channels and the SDK server (safe to call twice)."""
        if self._thread is not None:
            while True:  # make room for the stop marker; what is dropped was only live data
                try:
                    self._queue.put_nowait(None)
                    break
                except queue.Full:
                    try:
                        self._queue.get_nowait()
                    except queue.Empty:
                        pass
            self._thread.join(5.0)
            self._thread = None
        with self._lock:
            robots, self._robots = list(self._robots.values()), {}
        for r in robots:
            r.close()
        if self.server is not None:
            self.server.stop()
            self.server = None

    def status(self) -> dict[str, Any]:
        """What ``GET /api/foxglove`` shows."""
        with self._lock:
            robots = sorted(self._robots)
        return {"enabled": True, "sdk_port": self.port, "robots": robots, "messages": self.logged,
                "dropped": self.dropped, "subprotocols": list(SUBPROTOCOLS)}

    # -- bridge hand-off (Zenoh threads: never block) ----------------------------------------

    def on_frameset(self, robot_id: str, fs: Frameset, received_ns: int) -> None:
        self._offer("frame", robot_id, fs)

    def on_state(self, robot_id: str, st: State) -> None:
        self._offer("state", robot_id, st)

    def on_command(self, robot_id: str, cmd: Command) -> None:
        self._offer("cmd", robot_id, cmd)

    def _offer(self, kind: str, robot_id: str, item: Any) -> None:
        try:
            self._queue.put_nowait((kind, robot_id, item))
        except queue.Full:
            self.dropped += 1

    # -- the encoding thread -----------------------------------------------------------------

    def _run(self) -> None:
        while True:
            work = self._queue.get()
            if work is None:
                return
            kind, robot_id, item = work
            try:
                chans = self._channels(robot_id)
                if kind == "frame":
                    self._log_frame(chans, item)
                elif kind == "state":
                    self._log(chans, m.TOPIC_STATE, m.state_string(item), item.stamp_ns)
                else:
                    self._log(chans, m.TOPIC_SENT, m.sent_twist(item), item.stamp_ns)
            except Exception:  # noqa: BLE001 - one bad message must not end the live stream
                log.exception("Foxglove live: %s of %s not sent", kind, robot_id)

    def _channels(self, robot_id: str) -> _RobotChannels:
        with self._lock:
            chans = self._robots.get(robot_id)
            if chans is None:
                chans = self._robots[robot_id] = _RobotChannels(robot_id, self._context)
            return chans

    def _log_frame(self, chans: _RobotChannels, fs: Frameset) -> None:
        ns = fs.capture_ns
        raw = None
        if chans.channels[m.TOPIC_DEPTH].has_sinks():
            from robot_agent.codec import decode_depth

            try:
                raw = decode_depth(fs.depth_png).astype("<u2", copy=False).tobytes()
            except ValueError:
                raw = None  # an undecodable depth image: the other topics still go out
        now = time.monotonic()
        if chans.channels[m.TOPIC_TF_STATIC].has_sinks() and now - chans.tf_sent >= TF_PERIOD_S:
            self._log(chans, m.TOPIC_TF_STATIC, m.tf_static(ns), ns)
            chans.tf_sent = now
        for topic, msg in m.frame_messages(fs, raw):
            self._log(chans, topic, msg, ns)

    def _log(self, chans: _RobotChannels, topic: str, msg: dict[str, Any], ns: int) -> None:
        ch = chans.channels[topic]
        if not ch.has_sinks():
            return
        ch.log(self._encoder(m.TOPICS[topic])(msg), log_time=int(ns))
        self.logged += 1

    def _encoder(self, type_name: str) -> Callable[[dict[str, Any]], bytes]:
        enc = self._encoders.get(type_name)
        if enc is None:
            from server.recording.ros2writer import cdr_encoder

            enc = self._encoders[type_name] = cdr_encoder(type_name, m.MSGDEFS[type_name])
        return enc
