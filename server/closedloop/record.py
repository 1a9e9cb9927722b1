"""Record a closed-loop episode as an ordinary steerlab session, in-process.

The episode's agent publishes framesets and states on its own Zenoh session (no endpoints);
:class:`TappedZenoh` declares the recorder's subscribers on that session as it opens, before
the first tick, so the recording holds every frame from the episode's first tick. Samples are
decoded and handed to the normal :class:`~server.recording.manager.RecordingManager`, exactly
as the server's bridge does, so an episode is a session like any other: listed on the
Sessions page, open in the viewer, usable in datasets. Take-overs and hand-backs go into the
recording's events, stamped with the agent's clock, so the viewer marks them on the timeline
(collisions it marks from the recorded states).
"""

from __future__ import annotations

import logging
from typing import Any

from robot_agent.zenoh_config import ZenohSettings
from server.recording.collect import RobotSubscriber
from server.recording.manager import RecordingManager

log = logging.getLogger(__name__)


class TappedZenoh:
    """A ZenohSettings stand-in whose :meth:`open` also attaches ``subscriber`` to the new session."""

    def __init__(self, base: ZenohSettings, subscriber: RobotSubscriber) -> None:
        self.base, self.subscriber = base, subscriber

    def open(self) -> Any:
        session = self.base.open()
        self.subscriber.attach(session)
        return session


class EpisodeRecording:
    """One episode's session: start before the agent, feed it, stop after; see the module doc."""

    def __init__(self, recorder: RecordingManager, robot_id: str, metadata: dict[str, Any]) -> None:
        self.recorder, self.robot_id, self.metadata = recorder, robot_id, metadata
        # Backpressure: the episode runs as fast as it can and must never lose a frame, so the
        # agent's tick waits for room in the recorder's queue (the callback runs on its thread).
        self.subscriber = RobotSubscriber(ZenohSettings(), robot_id, recorder, backpressure=True)
        self.session_id: str | None = None
        self.end_ns: int | None = None

    def zenoh(self, base: ZenohSettings) -> TappedZenoh:
        """The settings to give the episode's agent."""
        return TappedZenoh(base, self.subscriber)

    def start(self) -> str:
        self.session_id = self.recorder.start(self.robot_id, self.metadata)
        return self.session_id

    def on_event(self, event: dict[str, Any], stamp_ns: int) -> None:
        self.recorder.mark(self.robot_id, event, stamp_ns)

    def cut(self, end_ns: int) -> None:
        """The episode's last tick (called on the agent's thread, before its next frame): frames
        and states stamped after ``end_ns`` are not recorded."""
        self.end_ns = end_ns
        self.subscriber.until_ns = end_ns

    def end(self) -> None:
        """Close the session, once the frame of the last tick has reached the recorder (bounded
        wait), so that it holds exactly the episode's frames."""
        if self.end_ns is None:
            self.subscriber.until_ns = -1  # the episode did not finish: record nothing more
        elif not self.subscriber.wait_for_capture(self.end_ns):
            log.warning("episode %s: the last frame did not reach the recorder", self.session_id)
        if self.session_id is not None:
            try:
                self.recorder.stop(self.robot_id)
            except Exception:
                log.exception("closing the episode's session %s failed", self.session_id)
                raise
