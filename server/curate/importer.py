"""Import an MCAP recorded elsewhere as a normal steerlab session (a new file in our layout).

Two kinds of input:

- **steerlab** files (our layout, e.g. exported from another lab machine): frames, commands
  sent and states are re-recorded as they are, color JPEG bytes unchanged.
- **ROS 2 bags** (MCAP, ``ros2msg`` schemas, CDR) with a color topic (``CompressedImage`` JPEG/PNG
  or ``Image`` rgb8/bgr8/rgba8/bgra8/mono8), a depth topic (``Image`` 16UC1/mono16 in mm, or 32FC1
  in metres) and a ``Twist``/``TwistStamped`` command topic. Topics are given by a
  :class:`TopicMap`; a role left empty is guessed when exactly one topic fits it. Color and
  depth are paired by capture time (header stamp, else log time) within ``max_skew_ms``; a
  frame's label is the last command at or before its capture.

The new session is written by the real :class:`~server.recording.RecordingManager`, so it gets
an id, a catalog row, a thumbnail and a label histogram like any recording.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from server.catalog.db import Catalog
from server.settings import DataDir

COLOR_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
DEPTH_TYPES = ("sensor_msgs/msg/Image",)
CMD_TYPES = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")
INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)


ProgressFn = Callable[[str, int, int], None]
"""``(phase, done, total)``: ``"reading"`` counts the messages decoded (total 0 when the file has
no statistics to say how many), ``"writing"`` the frames written to the new session."""

PROGRESS_EVERY = 16
"""Report progress every this many messages or frames (and at the end of each phase)."""


class ImportError_(ValueError):
    """The file cannot be imported; the message says what is missing and what the file has."""


@dataclass
class TopicMap:
    color: str | None = None
    depth: str | None = None
    cmd: str | None = None
    camera_info: str | None = None


@dataclass
class ImportResult:
    session_id: str
    frames: int
    source: str
    kind: str
    topics: dict[str, str | None] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"session_id": self.session_id, "frames": self.frames, "source": self.source, "kind": self.kind,
                "topics": self.topics, "skipped": self.skipped}


def _channels(path: Path) -> dict[str, str]:
    """topic -> schema name of every channel in the file."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is not None and summary.channels:
                return {c.topic: summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else ""
                        for c in summary.channels.values()}
            out: dict[str, str] = {}
            for schema, channel, _ in reader.iter_messages():
                out.setdefault(channel.topic, schema.name if schema else "")
            return out
    except Exception as exc:  # noqa: BLE001 - mcap raises many kinds on a damaged file
        raise ImportError_(f"{path} is not a readable MCAP file: {exc}") from None


def _pick(role: str, given: str | None, channels: dict[str, str], types: tuple[str, ...],
          exclude: set[str], hint: str = "") -> str | None:  # fmt: skip
    listing = ", ".join(f"{t} ({s})" for t, s in sorted(channels.items())) or "no topics"
    if given:
        if given not in channels:
            raise ImportError_(f"{role} topic {given!r} is not in the file; it has {listing}")
        if channels[given] not in types:
            raise ImportError_(f"{role} topic {given!r} is {channels[given]}, expected one of {', '.join(types)}")
        return given
    cands = [t for t, s in channels.items() if s in types and t not in exclude]
    if hint and len(cands) > 1:
        narrowed = [t for t in cands if hint in t.lower()]
        cands = narrowed or cands
    if len(cands) == 1:
        return cands[0]
    if role == "camera_info":
        return None
    what = "no topic fits" if not cands else f"{len(cands)} topics fit ({', '.join(sorted(cands))})"
    raise ImportError_(f"cannot choose the {role} topic: {what}; give it explicitly. The file has {listing}")


def _stamp(msg: Any, log_time: int) -> int:
    h = getattr(msg, "header", None)
    if h is not None:
        ns = int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec)
        if ns > 0:
            return ns
    return int(log_time)


def _pixels(msg: Any, channels: int, dtype: str) -> np.ndarray:
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    row = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)
    px = row[:, : msg.width * channels * dt.itemsize].copy().view(dt)
    return px.reshape(msg.height, msg.width, channels) if channels > 1 else px.reshape(msg.height, msg.width)


def color_jpeg(msg: Any, quality: int) -> bytes:
    """JPEG bytes of a ROS color message (JPEG kept as it is; anything else encoded)."""
    import cv2

    from robot_agent.codec import encode_color

    if hasattr(msg, "format"):
        data = bytes(msg.data)
        if "jpeg" in msg.format.lower() or "jpg" in msg.format.lower() or data[:2] == b"\xff\xd8":
            return data
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ImportError_(f"color image of format {msg.format!r} cannot be decoded")
        return encode_color(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), quality)
    enc = msg.encoding.lower()
    if enc in ("rgb8", "bgr8"):
        rgb = _pixels(msg, 3, "u1")
        rgb = rgb[..., ::-1] if enc == "bgr8" else rgb
    elif enc in ("rgba8", "bgra8"):
        px = _pixels(msg, 4, "u1")[..., :3]
        rgb = px[..., ::-1] if enc == "bgra8" else px
    elif enc == "mono8":
        rgb = np.repeat(_pixels(msg, 1, "u1")[..., None], 3, axis=2)
    else:
        raise ImportError_(f"color encoding {msg.encoding!r} is not supported (rgb8, bgr8, rgba8, bgra8, mono8)")
    return encode_color(np.ascontiguousarray(rgb), quality)


def depth_mm(msg: Any) -> np.ndarray:
    """Depth of a ROS Image as uint16 millimetres, 0 where invalid."""
    enc = msg.encoding.upper()
    if enc in ("16UC1", "MONO16"):
        return _pixels(msg, 1, "u2").astype(np.uint16)
    if enc == "32FC1":
        m = _pixels(msg, 1, "f4").astype(np.float64)
        mm = np.where(np.isfinite(m) & (m > 0) & (m < 65.535), np.round(m * 1000.0), 0.0)
        return mm.astype(np.uint16)
    raise ImportError_(f"depth encoding {msg.encoding!r} is not supported (16UC1 mm, 32FC1 m)")


def _recorder(paths: DataDir, catalog: Catalog, messages: int) -> Any:
    from server.recording import RecordingManager

    return RecordingManager(paths, catalog, queue_size=messages + 64)


def _message_count(files: list[Path], topics: list[str]) -> int:
    """How many messages ``files`` hold on ``topics``, from their summary statistics; 0 when a file has none."""
    from mcap.reader import make_reader

    total = 0
    for path in files:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is None or summary.statistics is None or not summary.statistics.channel_message_counts:
            return 0
        counts = summary.statistics.channel_message_counts
        total += sum(counts.get(cid, 0) for cid, ch in summary.channels.items() if ch.topic in topics)
    return total


def _no_progress(phase: str, done: int, total: int) -> None:
    """The default progress callback: nothing to report to."""


def import_mcap(paths: DataDir, catalog: Catalog, src: Path, mapping: TopicMap | None = None, *,
                robot_id: str = "imported", max_skew_ms: float = 20.0, jpeg_quality: int = 90,
                progress: ProgressFn | None = None) -> ImportResult:  # fmt: skip
    """Import ``src`` into a new session (see the module docstring). ``progress`` is called as
    the import reads and writes (:data:`ProgressFn`), so a long import can show how far it is."""
    from server.curate.rosbag2 import Rosbag2Error, storage_files
    from server.recording import ros2msgs as m

    src = Path(src)
    if src.is_dir():  # a rosbag2 folder: its metadata.yaml names the storage files, in order
        try:
            files = storage_files(src)
        except Rosbag2Error as exc:
            raise ImportError_(str(exc)) from None
    elif src.is_file():
        files = [src]
    else:
        raise ImportError_(f"no file or rosbag2 folder {src}")
    mapping = mapping or TopicMap()
    channels: dict[str, str] = {}
    for path in files:
        channels.update(_channels(path))
    ours = {m.TOPIC_COLOR, m.TOPIC_FRAME} <= set(channels) and bool({m.TOPIC_DEPTH, m.TOPIC_DEPTH_LEGACY} & set(channels))
    if ours and not any((mapping.color, mapping.depth, mapping.cmd)):
        if len(files) > 1:
            raise ImportError_(f"{src}: a steerlab recording split over {len(files)} storage files; import each file")
        return _import_steerlab(paths, catalog, files[0], robot_id, progress or _no_progress)
    return _import_ros2(paths, catalog, src, files, mapping, channels, robot_id, max_skew_ms, jpeg_quality,
                        progress or _no_progress)  # fmt: skip


def _import_steerlab(paths: DataDir, catalog: Catalog, src: Path, robot_id: str, progress: ProgressFn) -> ImportResult:
    from dataclasses import fields

    from robot_agent.codec import encode_depth
    from robot_agent.protocol import (
        AppliedCommand,
        Command,
        Frameset,
        Intrinsics,
        Mode,
        State,
    )
    from server.curate.frames import MODES, FrameReader, build_index

    idx = build_index(src)
    meta = idx.metadata.get("steerlab.session", {})
    cam = idx.metadata.get("steerlab.camera", {})
    w, h = idx.width, idx.height
    k = Intrinsics(w, h, float(cam.get("fx", 0.8 * w)), float(cam.get("fy", 0.8 * h)), float(cam.get("cx", w / 2)),
                   float(cam.get("cy", h / 2)), float(cam.get("depth_scale", 0.001)))  # fmt: skip
    rec = _recorder(paths, catalog, idx.n + len(idx.sent_ns) + len(idx.state_ns))
    rid = robot_id if robot_id != "imported" else (meta.get("robot_id") or robot_id)
    sid = rec.start(rid, {"operator": meta.get("operator", ""), "world": meta.get("world", ""), "seed": meta.get("seed", ""),
                          "imported_from": src.name, "source_session": meta.get("session_id", ""),
                          "source_started_at": meta.get("started_at", "")})  # fmt: skip
    try:
        for j, ns in enumerate(idx.sent_ns.tolist()):
            rec.on_command_sent(rid, Command(j + 1, ns, float(idx.sent_linear[j]), float(idx.sent_angular[j]),
                                             Mode.TELEOP, "import"))  # fmt: skip
        state_fields = {f.name for f in fields(State)}
        progress("writing", 0, idx.n)
        with FrameReader(src, idx) as r:
            for i in range(idx.n):
                if i and i % PROGRESS_EVERY == 0:
                    progress("writing", i, idx.n)
                mode = Mode[MODES[int(idx.mode[i])].upper()]
                ap = AppliedCommand(int(idx.cmd_seq[i]), float(idx.linear[i]), float(idx.angular[i]), mode)
                fs = Frameset(int(idx.seq[i]), int(idx.capture_ns[i]), k, ap, r.color_jpeg(i), encode_depth(r.depth_mm(i).copy()))
                rec.on_frameset(rid, fs, int(idx.capture_ns[i]))
        for j, ns in enumerate(idx.state_ns.tolist()):
            st = {"robot_id": rid, "stamp_ns": ns, "mode": "teleop", "applied": {}, "collisions": int(idx.state_collisions[j]),
                  "in_collision": bool(idx.state_in_collision[j]), "watchdog_ok": bool(idx.state_watchdog_ok[j]),
                  "stop_reason": idx.state_stop[j]}  # fmt: skip
            rec.on_state(rid, State(**{a: b for a, b in st.items() if a in state_fields}))
        progress("writing", idx.n, idx.n)
    finally:
        summary = rec.stop(rid)
    return ImportResult(sid, int(summary.get("frames", 0)), str(src), "steerlab")


def _decoded(files: list[Path], topics: list[str], make_reader: Any, factory: Any) -> Any:
    """(message, channel, decoded) of ``topics`` from each file in turn (a bag's storage files)."""
    for path in files:
        with open(path, "rb") as f:
            for _s, ch, m, msg in make_reader(f, decoder_factories=[factory()]).iter_decoded_messages(topics=topics):
                yield m, ch, msg


def _import_ros2(paths: DataDir, catalog: Catalog, src: Path, files: list[Path], mapping: TopicMap, channels: dict[str, str],
                 robot_id: str, max_skew_ms: float, quality: int, progress: ProgressFn) -> ImportResult:  # fmt: skip
    import cv2
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from robot_agent.codec import encode_depth
    from robot_agent.protocol import AppliedCommand, Command, Frameset, Intrinsics, Mode

    depth_t = _pick("depth", mapping.depth, channels, DEPTH_TYPES, set(), hint="depth")
    color_t = _pick("color", mapping.color, channels, COLOR_TYPES, {depth_t} if depth_t else set(), hint="color")
    cmd_t = _pick("cmd", mapping.cmd, channels, CMD_TYPES, set(), hint="cmd")
    info_t = _pick("camera_info", mapping.camera_info, channels, INFO_TYPES, set(), hint="color")
    if color_t == depth_t:
        raise ImportError_("color and depth must be different topics")
    colors: list[tuple[int, bytes, tuple[int, int]]] = []
    depths: list[tuple[int, bytes, tuple[int, int]]] = []
    cmds: list[tuple[int, float, float]] = []
    intrinsics: list[Any] = []
    topics = [t for t in (color_t, depth_t, cmd_t, info_t) if t]
    try:
        expected = _message_count(files, topics)
    except Exception:  # noqa: BLE001 - the count only sizes the progress bar; decoding below reports damage
        expected = 0
    progress("reading", 0, expected)
    read = 0
    try:
        for m, ch, msg in _decoded(files, topics, make_reader, DecoderFactory):
            read += 1
            if read % PROGRESS_EVERY == 0:
                progress("reading", read, max(expected, read))
            t = _stamp(msg, m.log_time)
            if ch.topic == color_t:
                jpeg = color_jpeg(msg, quality)
                shape = (msg.height, msg.width) if hasattr(msg, "height") else None
                colors.append((t, jpeg, shape or (0, 0)))
            elif ch.topic == depth_t:
                d = depth_mm(msg)
                depths.append((t, encode_depth(d), d.shape))
            elif ch.topic == cmd_t:
                tw = getattr(msg, "twist", msg)
                cmds.append((t, float(tw.linear.x), float(tw.angular.z)))
            elif ch.topic == info_t and not intrinsics:
                intrinsics.append(msg)
    except ImportError_:
        raise
    except Exception as exc:  # noqa: BLE001 - any decoding failure is a bad input file
        raise ImportError_(f"{src}: cannot decode messages: {exc}") from None
    progress("reading", read, read)
    if not colors or not depths or not cmds:
        empty = [n for n, v in (("color", colors), ("depth", depths), ("cmd", cmds)) if not v]
        raise ImportError_(f"{src}: no messages on the {', '.join(empty)} topic(s)")
    colors.sort(key=lambda x: x[0])
    depths.sort(key=lambda x: x[0])
    cmds.sort(key=lambda x: x[0])
    td = np.asarray([d[0] for d in depths], np.int64)
    tc = np.asarray([c[0] for c in cmds], np.int64)
    skew = int(max_skew_ms * 1e6)
    used = np.zeros(len(td), bool)
    skipped = {"unpaired": 0, "before_first_command": 0}
    frames = []
    for t, jpeg, _shape in colors:
        j = int(np.searchsorted(td, t))
        best = min((k for k in (j - 1, j) if 0 <= k < len(td)), key=lambda k: abs(int(td[k]) - t))
        if abs(int(td[best]) - t) > skew or used[best]:
            skipped["unpaired"] += 1
            continue
        c = int(np.searchsorted(tc, t, side="right")) - 1
        if c < 0:
            skipped["before_first_command"] += 1
            continue
        used[best] = True
        frames.append((t, jpeg, depths[best], c))
    if not frames:
        raise ImportError_(f"{src}: no color frame has a depth frame within {max_skew_ms:g} ms and a command before it")
    first = cv2.imdecode(np.frombuffer(frames[0][1], np.uint8), cv2.IMREAD_COLOR)
    if first is None:
        raise ImportError_(f"{src}: the first color frame is not a decodable image")
    h, w = first.shape[:2]
    if intrinsics:
        K = list(intrinsics[0].k)
        sx, sy = w / max(1, intrinsics[0].width or w), h / max(1, intrinsics[0].height or h)
        k = Intrinsics(w, h, K[0] * sx, K[4] * sy, K[2] * sx, K[5] * sy)
    else:
        k = Intrinsics(w, h, 0.8 * w, 0.8 * w, w / 2, h / 2)  # unknown: a 64-degree guess, noted in metadata
    rec = _recorder(paths, catalog, len(frames) + len(cmds))
    sid = rec.start(robot_id, {"operator": "import", "imported_from": src.name, "world": "",
                               "topics": {"color": color_t, "depth": depth_t, "cmd": cmd_t, "camera_info": info_t},
                               "intrinsics": "camera_info" if intrinsics else "estimated",
                               "max_skew_ms": max_skew_ms})  # fmt: skip
    try:
        for j, (t, lin, ang) in enumerate(cmds):
            rec.on_command_sent(robot_id, Command(j + 1, t, lin, ang, Mode.TELEOP, "import"))
        progress("writing", 0, len(frames))
        for i, (t, jpeg, (_td, png, shape), c) in enumerate(frames):
            if i and i % PROGRESS_EVERY == 0:
                progress("writing", i, len(frames))
            if tuple(shape) != (h, w):
                from robot_agent.codec import decode_depth

                png = encode_depth(cv2.resize(decode_depth(png), (w, h), interpolation=cv2.INTER_NEAREST))
            ap = AppliedCommand(c + 1, cmds[c][1], cmds[c][2], Mode.TELEOP)
            rec.on_frameset(robot_id, Frameset(i + 1, t, k, ap, jpeg, png), t)
        progress("writing", len(frames), len(frames))
    finally:
        summary = rec.stop(robot_id)
    return ImportResult(sid, int(summary.get("frames", 0)), str(src), "ros2",
                        {"color": color_t, "depth": depth_t, "cmd": cmd_t, "camera_info": info_t}, skipped)
