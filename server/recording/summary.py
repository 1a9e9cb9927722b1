"""Facts read back from a recorded MCAP file: counts, label histogram, a thumbnail.

Used after recovery (where the writer's own counts died with the process) and for the
thumbnail of every session (the middle frame is only known once the session has ended).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from server.recording import ros2msgs as m
from server.recording.writer import empty_histogram, level_key

THUMB_WIDTH = 120

log = logging.getLogger(__name__)


@dataclass
class FileFacts:
    """What a scan of a file's messages finds."""

    frames: int = 0
    first_capture_ns: int | None = None
    last_capture_ns: int | None = None
    first_seq: int | None = None
    last_seq: int | None = None
    lost_gap: int = 0
    lost_overflow: int = 0
    lost_bad: int = 0
    histogram: dict[str, int] = field(default_factory=empty_histogram)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    def add_frame(self, info: Any) -> None:
        self.frames += 1
        ns = int(info.capture_ns)
        self.first_capture_ns = ns if self.first_capture_ns is None else min(self.first_capture_ns, ns)
        self.last_capture_ns = ns if self.last_capture_ns is None else max(self.last_capture_ns, ns)
        self.first_seq = info.frame_seq if self.first_seq is None else self.first_seq
        self.last_seq = info.frame_seq
        self.histogram[level_key(float(info.angular))] += 1

    def add_event(self, text: str) -> None:
        try:
            event = json.loads(text)
        except json.JSONDecodeError:
            return
        if event.get("type") == "gap":
            self.lost_gap += int(event.get("lost", 0))
        elif event.get("type") == "overflow":
            self.lost_overflow += int(event.get("lost", 0))
        elif event.get("type") == "bad_frame":
            self.lost_bad += 1

    @property
    def duration_s(self) -> float:
        if self.first_capture_ns is None or self.last_capture_ns is None:
            return 0.0
        return (self.last_capture_ns - self.first_capture_ns) / 1e9


def decoded(path: Path, topics: list[str] | None = None, **kwargs: Any) -> Iterator[tuple[Any, Any, Any]]:
    """(channel, message record, decoded ROS message) of a finished file, in log-time order."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, ros in reader.iter_decoded_messages(topics=topics, **kwargs):
            yield channel, message, ros


def scan(path: Path) -> FileFacts:
    """Count frames, sum loss events and build the label histogram of a finished file."""
    from mcap.reader import make_reader

    facts = FileFacts()
    for channel, _msg, ros in decoded(path, topics=[m.TOPIC_FRAME, m.TOPIC_EVENTS]):
        if channel.topic == m.TOPIC_FRAME:
            facts.add_frame(ros)
        else:
            facts.add_event(ros.data)
    with open(path, "rb") as f:
        for meta in make_reader(f).iter_metadata():
            facts.metadata[meta.name] = dict(meta.metadata)
    return facts


def write_thumbnail(path: Path, out: Path, first_ns: int | None, last_ns: int | None) -> bool:
    """Save a small JPEG of the color frame nearest the middle of the session; False if none."""
    import cv2
    import numpy as np

    if first_ns is None or last_ns is None:
        return False
    mid = first_ns + (last_ns - first_ns) // 2
    jpeg = None
    for _channel, _msg, ros in decoded(path, topics=[m.TOPIC_COLOR], starting_at=mid):
        jpeg = bytes(ros.data)
        break
    if jpeg is None:
        return False
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        return False
    h, w = img.shape[:2]
    small = cv2.resize(img, (THUMB_WIDTH, max(1, round(h * THUMB_WIDTH / w))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 80])
    if not ok:
        return False
    tmp = out.with_name(out.name + ".tmp")
    try:
        tmp.write_bytes(buf.tobytes())
        os.replace(tmp, out)
    except OSError as exc:  # a full disk: the session is kept, only without a thumbnail
        tmp.unlink(missing_ok=True)
        log.warning("no thumbnail for %s: %s", path.name, exc)
        return False
    return True
