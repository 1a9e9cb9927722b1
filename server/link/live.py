"""Live frames for browser viewers: the newest frame only, never a queue.

Each viewer's socket loop waits for the robot's :class:`~server.link.bridge.LatestFrame` slot to
change, takes whatever is newest, and sends it. While a send is in flight newer frames simply
replace older ones in the slot, so a slow browser sees a lower frame rate, never a growing
delay.

Color goes out as the JPEG the agent sent. Depth is colorized once per frame (shared by all
viewers of a robot) and JPEG-encoded, off the event loop.

Wire format of one binary WebSocket message::

    u32 little-endian header length | header JSON (UTF-8) | color JPEG | depth JPEG

The header holds ``seq``, ``capture_ns``, ``received_ns``, ``sent_ns``, ``applied`` and the
byte lengths ``color_len`` and ``depth_len``. The viewer answers each frame it has shown with
a text message ``{"ack": seq}``; the server keeps at most :data:`IN_FLIGHT` frames unanswered,
because TCP and browser buffers would otherwise hold a queue of old frames.
"""

from __future__ import annotations

import asyncio
import json
import struct
import threading
import time
from typing import Any

from robot_agent.protocol import Frameset

_U32 = struct.Struct("<I")
DEPTH_JPEG_QUALITY = 80
IN_FLIGHT = 2


def colorized_depth_jpeg(depth_png: bytes, quality: int = DEPTH_JPEG_QUALITY) -> bytes:
    """Decode 16-bit depth, false-color it and encode as JPEG (for display only)."""
    from robot_agent.codec import colorize_depth, decode_depth, encode_color

    return encode_color(colorize_depth(decode_depth(depth_png)), quality)


class DepthCache:
    """Colorized depth of the newest frame of each robot, computed once for all viewers.

    With many viewers every one of them asks for the same frame at once: the first computes
    it, the others wait for that result instead of colorizing it again on other threads, and
    a viewer finding it made already (:meth:`cached`) does not leave the event loop at all.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cache: dict[str, tuple[int, bytes]] = {}
        self._computing: dict[str, threading.Lock] = {}  # one colorization per robot at a time
        self.errors = 0
        self.computed = 0

    def cached(self, robot_id: str, seq: int) -> bytes | None:
        """The colorized depth of frame ``seq`` if it has been made (cheap: for the event loop)."""
        with self._lock:
            hit = self._cache.get(robot_id)
        return hit[1] if hit is not None and hit[0] == seq else None

    def get(self, robot_id: str, fs: Frameset) -> bytes:
        """The colorized depth of ``fs``, made now if no viewer has made it yet (blocking)."""
        hit = self.cached(robot_id, fs.seq)
        if hit is not None:
            return hit
        with self._lock:
            gate = self._computing.setdefault(robot_id, threading.Lock())
        with gate:
            hit = self.cached(robot_id, fs.seq)  # made by another viewer's thread meanwhile
            if hit is not None:
                return hit
            try:
                jpeg = colorized_depth_jpeg(fs.depth_png)
            except Exception:  # noqa: BLE001 - a bad depth image shows as missing, counted
                self.errors += 1
                jpeg = b""
            self.computed += 1
            with self._lock:
                self._cache[robot_id] = (fs.seq, jpeg)
        return jpeg


def pack_frame(fs: Frameset, received_ns: int, depth_jpeg: bytes, extra: dict[str, Any] | None = None) -> bytes:
    """Build one live message (see the module docstring)."""
    header = {
        "seq": fs.seq,
        "capture_ns": fs.capture_ns,
        "received_ns": received_ns,
        "sent_ns": time.time_ns(),
        "applied": fs.applied.to_dict(),
        "width": fs.intrinsics.width,
        "height": fs.intrinsics.height,
        "color_len": len(fs.color_jpeg),
        "depth_len": len(depth_jpeg),
    }
    if extra:
        header.update(extra)
    raw = json.dumps(header, separators=(",", ":")).encode("utf-8")
    return b"".join((_U32.pack(len(raw)), raw, fs.color_jpeg, depth_jpeg))


def unpack_frame(msg: bytes) -> tuple[dict[str, Any], bytes, bytes]:
    """Inverse of :func:`pack_frame` (tests and benchmarks)."""
    (n,) = _U32.unpack_from(msg, 0)
    header = json.loads(msg[4 : 4 + n])
    c0 = 4 + n
    c1 = c0 + header["color_len"]
    return header, msg[c0:c1], msg[c1 : c1 + header["depth_len"]]


async def stream_latest(slot: Any, robot_id: str, depth: DepthCache, send: Any, want_depth: bool = True,
                        stats: dict[str, int] | None = None, credits: asyncio.Semaphore | None = None) -> None:
    """Send the newest frame of ``slot`` each time it changes, until ``send`` fails.

    ``send`` is an async callable taking bytes. ``credits`` is flow control: one is taken
    per frame sent and the viewer gives it back when it has shown the frame, so at most that
    many frames are ever in flight (in TCP buffers, in the browser) and a slow viewer always
    gets the newest frame rather than a backlog. ``stats`` (optional) counts frames sent and
    frames skipped because a newer one replaced them while we were busy.
    """
    ev = slot.register()
    last_version = 0
    try:
        while True:
            if credits is not None:
                await credits.acquire()
            version, fs, received_ns = slot.get()
            if fs is None or version == last_version:
                ev.clear()
                # Re-check after clearing, so a put between get() and clear() is not lost.
                if slot.get()[0] == last_version:
                    await ev.wait()
                if credits is not None:
                    credits.release()  # nothing was sent: give the credit back
                continue
            if stats is not None:
                skipped = version - last_version - 1 if last_version else 0
                stats["skipped"] = stats.get("skipped", 0) + max(0, skipped)
                stats["sent"] = stats.get("sent", 0) + 1
            last_version = version
            depth_jpeg = b""
            if want_depth:
                made = depth.cached(robot_id, fs.seq)
                depth_jpeg = made if made is not None else await asyncio.to_thread(depth.get, robot_id, fs)
            await send(pack_frame(fs, received_ns, depth_jpeg))
    finally:
        slot.unregister(ev)
