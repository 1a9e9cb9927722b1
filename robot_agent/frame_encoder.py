"""Encoding and publishing framesets off the agent's loop thread, in capture order.

A tick of the agent loop used to render, add noise, JPEG-encode the color image, PNG-encode the
depth image and publish, all on the loop thread: on a busy CPU the ~3 ms of encoding made the
loop miss ticks. Here the loop only hands over the raw frame with its metadata (seq, capture
time, the command applied at capture), already fixed; the encoding runs on two threads of its
own, one JPEG and one PNG at the same time (OpenCV releases the GIL while it encodes), and one
of them publishes. Framesets leave in exactly the order they were submitted, with the seq and
label the loop gave them, so the wire is the same as with inline encoding.

The loop hands over a :class:`~robot_agent.hardware.base.CameraFrame` that may still be unfinished
(:meth:`Camera.capture_deferred`): the sim's noise model then runs here as well, the color noise on
the JPEG thread and the depth noise on the PNG thread, and the loop is left with the render alone.
The frame's random draw was taken at capture, so the images do not depend on which thread runs it.

Back-pressure: at most ``depth`` frames wait. When the encoder falls that far behind,
:meth:`FrameEncoder.submit` blocks the loop, which then counts missed ticks exactly as a slow
inline encode did; nothing is dropped silently. :meth:`close` publishes every frame still
queued before it returns, so stopping the agent never loses a captured frame; :meth:`flush`
waits for the frames submitted so far (the agent does before it reports its loop finished).
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
from collections.abc import Callable
from concurrent.futures import Future

from robot_agent import codec
from robot_agent.hardware.base import CameraFrame
from robot_agent.protocol import Frameset

log = logging.getLogger("steerlab.agent.encoder")

DEFAULT_DEPTH = 3  # frames: ~100 ms at 30 Hz, so a starved encoder adds bounded latency
_END = None


class FrameEncoder:
    """Two encoder threads: ``frame-jpeg`` encodes color and publishes, ``frame-png`` encodes depth."""

    def __init__(self, publish: Callable[[bytes], None], jpeg_quality: int, on_sent: Callable[[], None],
                 depth: int = DEFAULT_DEPTH) -> None:
        self._publish, self._on_sent, self._quality = publish, on_sent, jpeg_quality
        self._jobs: queue.Queue[tuple[Frameset, CameraFrame, Future[bytes]] | None] = queue.Queue(depth)
        self._png_jobs: queue.Queue[tuple[CameraFrame, Future[bytes]] | None] = queue.Queue()
        self._threads = [threading.Thread(target=self._color_and_publish, name="frame-jpeg", daemon=True),
                         threading.Thread(target=self._depth, name="frame-png", daemon=True)]
        self.errors = 0
        self._submitted = 0
        self._done = 0
        self._cond = threading.Condition()
        for t in self._threads:
            t.start()

    def submit(self, frame: Frameset, images: CameraFrame) -> None:
        """Queue ``frame`` (its image fields empty) for encoding with the images of ``images``."""
        png: Future[bytes] = Future()
        with self._cond:
            self._submitted += 1
        self._png_jobs.put((images, png))
        self._jobs.put((frame, images, png))  # blocks while ``depth`` frames wait

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until every frame submitted so far is published (or failed); False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self._done >= self._submitted, timeout)

    def close(self, timeout: float = 10.0) -> None:
        """Encode and publish what is queued, then end both threads."""
        self._jobs.put(_END)
        self._threads[0].join(timeout)
        self._png_jobs.put(_END)
        self._threads[1].join(timeout)

    def _depth(self) -> None:
        while (job := self._png_jobs.get()) is not _END:
            images, fut = job
            try:
                fut.set_result(codec.encode_depth(images.depth_mm))
            except Exception as exc:  # noqa: BLE001 - handed to the publishing thread
                fut.set_exception(exc)

    def _color_and_publish(self) -> None:
        while (job := self._jobs.get()) is not _END:
            frame, images, png = job
            try:
                jpeg = codec.encode_color(images.color, self._quality)
                self._publish(dataclasses.replace(frame, color_jpeg=jpeg, depth_png=png.result()).encode())
                self._on_sent()
            except Exception:  # noqa: BLE001 - one bad frame must not end the stream
                self.errors += 1
                log.exception("frame %d not published", frame.seq)
            with self._cond:
                self._done += 1
                self._cond.notify_all()
